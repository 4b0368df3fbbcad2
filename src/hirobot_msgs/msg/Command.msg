# One decision of the high-level policy: the atomic skill the low level should run now.
# Published on /hirobot/command; the low level conditions its action chunks on `skill`.

# What made the high level run this inference.
uint8 TRIGGER_PERIODIC=0      # the regular re-plan (every 1 s by default)
uint8 TRIGGER_INTERJECTION=1  # a user interjection arrived
uint8 TRIGGER_PROMPT=2        # a new task prompt arrived

builtin_interfaces/Time stamp  # time of the newest observation the decision was made on
uint64 seq                     # increases by one per published command, starting at 1
string skill                   # atomic command for the low level, e.g. "pick up the paper cup"
string utterance               # what the robot says with it; empty for none (also sent as an Utterance)
uint8 trigger                  # one of TRIGGER_*
string user_text               # the prompt or interjection that triggered it; empty when periodic
