"""Topic and service names of the hirobot graph: the one place they are spelled out.

Everything lives under /hirobot so a bag of "the whole graph" is simply ``/hirobot/*``. The table in
the README lists types, rates and QoS.
"""

PROMPT = "/hirobot/prompt"                  # std_msgs/String: a new task from the user
INTERJECTION = "/hirobot/interjection"      # std_msgs/String: mid-task feedback from the user
COMMAND = "/hirobot/command"                # hirobot_msgs/Command: high level -> low level
UTTERANCE = "/hirobot/utterance"            # hirobot_msgs/Utterance: high level -> text-to-speech
ACTION_CHUNK = "/hirobot/action_chunk"      # hirobot_msgs/ActionChunk: low level -> robot bridge
JOINT_STATES = "/hirobot/joint_states"      # sensor_msgs/JointState, 50 Hz
EPISODE_STATUS = "/hirobot/episode_status"  # hirobot_msgs/EpisodeStatus
AUDIO_IN = "/hirobot/audio/in"              # hirobot_msgs/AudioChunk: microphone, 16 kHz mono
AUDIO_OUT = "/hirobot/audio/out"            # hirobot_msgs/AudioChunk: synthesized speech
RESET = "/hirobot/reset"                    # hirobot_msgs/srv/ResetEpisode


def camera(name: str) -> str:
    """Image topic of one camera, e.g. camera("wrist") -> /hirobot/camera/wrist/image_raw."""
    return f"/hirobot/camera/{name}/image_raw"
