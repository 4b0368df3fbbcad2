"""High-level policy of Hi Robot: a small VLM that turns prompts, images and interjections into atomic commands and utterances."""
