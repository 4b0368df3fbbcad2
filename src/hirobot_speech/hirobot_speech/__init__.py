"""Speech for hirobot: offline speech-to-text for interjections and text-to-speech for the robot's utterances."""
