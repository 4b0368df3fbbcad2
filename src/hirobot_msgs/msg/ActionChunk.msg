# A chunk of future actions from the low-level policy, executed by the robot bridge.
# Row i is the action for time header.stamp + i * control_period.

std_msgs/Header header   # stamp: time of the observation the chunk was computed from
uint32 horizon           # H, number of rows
uint32 action_dim        # D, e.g. 7 (one arm), 14 (two arms), 16 (mobile bimanual)
float32 control_period   # seconds between consecutive rows, e.g. 0.02 for 50 Hz
float32[] data           # row-major H x D actions; len(data) == horizon * action_dim
uint64 command_seq       # Command.seq this chunk was conditioned on (0: none)
string command           # the skill text it was conditioned on
