# A contiguous block of PCM audio, for microphones (/hirobot/audio/in) and speech output (/hirobot/audio/out).

std_msgs/Header header   # stamp: capture (or synthesis) time of the first sample
uint32 sample_rate       # Hz; the speech-to-text path expects 16000
uint8 channels           # interleaved channel count; the speech path expects 1 (mono)
int16[] samples          # signed 16-bit PCM, interleaved when channels > 1
