# The nodes `hirobot launch` starts, each in its own process (as `ros2 launch hirobot_bringup
# hirobot.launch.py` does on a full ROS 2 install). Per node:
#   package, executable   what `ros2 run <package> <executable>` would run
#   name                  the node name (its section in the parameter file)
#   respawn               restart it when it exits (respawn_delay seconds later)
#   required              when it exits, shut the whole graph down
#   enabled               false: listed but not started (turn on with --enable NAME)
parameters: params.yaml   # relative to this file
nodes:
  - name: robot_bridge
    package: hirobot_sim
    executable: robot_bridge
    required: true
  - name: low_level
    package: hirobot_low
    executable: low_level
    enabled: false          # until the domain's checkpoint has been trained (issue 4)
  - name: high_level
    package: hirobot_high
    executable: high_level
    enabled: false          # the demo and the evaluation enable it (--enable high_level)
  - name: text_to_speech
    package: hirobot_speech
    executable: text_to_speech
    enabled: false
  - name: speech_to_text
    package: hirobot_speech
    executable: speech_to_text
    enabled: false
  - name: microphone
    package: hirobot_speech
    executable: microphone
    enabled: false
  - name: console
    package: hirobot_bringup
    executable: console
    respawn: true
    respawn_delay: 1.0
  - name: bag_recorder
    package: hirobot_bringup
    executable: bag_recorder
    enabled: false
