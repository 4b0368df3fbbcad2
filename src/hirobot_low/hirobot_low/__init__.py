"""Low-level policy of Hi Robot: a pi0-style flow-matching VLA that turns images, a command and the joint state into action chunks."""
