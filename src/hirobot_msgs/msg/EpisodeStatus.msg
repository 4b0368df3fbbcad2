# State of the current episode, published by the robot bridge (sim or real).

uint8 STATE_IDLE=0
uint8 STATE_RUNNING=1
uint8 STATE_SUCCEEDED=2
uint8 STATE_FAILED=3

std_msgs/Header header
string domain          # table_bussing | sandwich | grocery
uint32 seed
string task            # task id or spec name
string goal            # coarse goal in words
uint8 state            # one of STATE_*
float32 progress       # task progress in [0, 1]: fraction of objects correctly placed
uint32 violations      # forbidden objects moved so far
float64 elapsed        # seconds since the episode started
