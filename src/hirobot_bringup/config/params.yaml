# Parameters of every hirobot node, one section per node name (ROS 2 parameter file format).
console:
  ros__parameters: {}

bag_recorder:
  ros__parameters:
    output: ""                # "" = bags/hirobot_<date>-<time>
    topics: ["/hirobot/prompt", "/hirobot/interjection", "/hirobot/command", "/hirobot/utterance",
             "/hirobot/action_chunk", "/hirobot/joint_states", "/hirobot/episode_status"]
    compression: none         # none | zstd | lz4 (MCAP chunk compression)
    flush_period: 0.5         # seconds; the most a killed recorder can lose
    discovery_period: 0.25

bag_player:
  ros__parameters:
    rate: 1.0
    loop: false
    start_offset: 0.0
    wait_for_subscribers: 1.0
