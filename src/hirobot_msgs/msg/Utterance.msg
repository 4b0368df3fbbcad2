# Something the robot says to the user (from the high-level policy), spoken by text-to-speech.

builtin_interfaces/Time stamp
string text
uint64 command_seq   # Command.seq it came with (0: not tied to a command)
