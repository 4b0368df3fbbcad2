# Parameters of every hirobot node, one section per node name (ROS 2 parameter file format).
robot_bridge:
  ros__parameters:
    domain: table_bussing     # table_bussing | sandwich | grocery
    seed: 0
    task: ""                  # "" = the domain's task for this seed; e.g. only_trash, vegetarian, sweet:2
    camera_rate: 10.0
    status_rate: 2.0
    chunk_timeout: 0.5        # seconds with nothing to play before holding position

low_level:
  ros__parameters:
    checkpoint: checkpoints/low_table_bussing   # relative paths resolve against the repo (HIROBOT_ROOT)
    rate: 10.0                # chunks per second
    threads: 1                # torch threads
    max_image_age: 0.5        # seconds; older camera frames count as missing
    guide_time: 0.5           # each chunk starts from the rest of the last one at this flow time; 0: fresh chunks
    fresh_commands: ["go to "] # commands starting so are sampled fresh all the same (the base's drives)
    ready_pose: true          # picks start from the demos' start pose (a scripted move there first); home is that move
    pick_retry_s: 5.0         # a pick acted on this long under one command has missed: it starts over from there; 0: never
    base_hold: true           # a mobile base stands still under pick, put and home commands, as in every demo

high_level:
  ros__parameters:
    domain: table_bussing     # must match robot_bridge's
    checkpoint: checkpoints/high
    method: vlm               # vlm | zero_shot (the zero-shot language-model baseline)
    period: 1.0               # seconds between periodic re-plans (user messages re-plan at once)
    threads: 1
    max_image_age: 1.0
    affordances: true         # decode only commands the grounding head sees as possible (checkpoints with one)
    affordance_threshold: 0.5 # how sure the head must be that an object is there to allow its pick
    constrain_utterances: true # say only sentences p_gen taught it (false: free text, which garbles names)
    utterance_beams: 4        # beam width of the search for the likeliest of those sentences
    demo_order_margin: -1.0   # a new pick: the object the demos take first, of those the VLM scores within this many nats of its own; -1: the checkpoint's (1 in bussing), 0: off
    put_under_way_last: true  # a put still under way (the gripper holds) when the user spoke: after their words, as in training
    keep_word: true           # no pick its own words rule out ("Ok, I'll leave the bowl.", "Ok, I'll stop here."), said before or now
    grip_gate: true           # the gripper holds something: no pick; it holds nothing: no put (every domain)
    drive_gate: true          # a drive under way: no pick or put until the base stands at its stop (grocery; the joint state's base pose)
    place_gate: true          # no basket skill farther than 0.3 m from the checkout table's stop (grocery; the joint state's base pose)
    look_checkpoint: auto     # on arrival at the shelf, which items it holds (the overview camera at full resolution); no pick of others (grocery): auto = checkpoints/look_<domain> where the domain has a look, "" = off
    home_margin: -1.0         # a first home with picks afforded needs this many nats over the likeliest pick; -1: the checkpoint's (1 in bussing), 0: off
    words_margin: -1.0        # the demo-order choice also weighs picks the words push down at most this many nats more than its own (against "clean up the table"); -1: the checkpoint's (0.5 in bussing), 0: off (off, too, with demo_order_margin 0)

text_to_speech:
  ros__parameters:
    engine: espeak-ng
    voice: en-us
    wav_dir: ""               # "" = no WAV files; else one file per utterance here
    play: true                # to the sound device, when there is one

speech_to_text:
  ros__parameters:
    engine: whisper           # whisper (Whisper tiny.en, rescoring the expected phrases) or pocketsphinx
    model_dir: ""             # whisper: another faster-whisper model directory ("" = the shipped tiny.en)
    min_confidence: 0.6       # below it: nothing is published (logged as not understood)
    output_topic: /hirobot/interjection
    domain: ""                # scene to expect before the first episode status
    seed: 0

microphone:
  ros__parameters:
    device: ""                # "" = the default input device

console:
  ros__parameters: {}

bag_recorder:
  ros__parameters:
    output: ""                # "" = bags/hirobot_<date>-<time>
    topics: ["/hirobot/prompt", "/hirobot/interjection", "/hirobot/command", "/hirobot/utterance",
             "/hirobot/action_chunk", "/hirobot/joint_states", "/hirobot/episode_status",
             "/hirobot/camera/shoulder/image_raw", "/hirobot/camera/wrist/image_raw", "/hirobot/camera/front/image_raw",
             "/hirobot/camera/base/image_raw", "/hirobot/camera/left_wrist/image_raw",
             "/hirobot/camera/right_wrist/image_raw", "/hirobot/audio/in", "/hirobot/audio/out"]
    compression: none         # none | zstd | lz4 (MCAP chunk compression)
    flush_period: 0.5         # seconds; the most a killed recorder can lose
    discovery_period: 0.25

bag_player:
  ros__parameters:
    rate: 1.0
    loop: false
    start_offset: 0.0
    wait_for_subscribers: 1.0
