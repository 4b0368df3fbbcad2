"""Starts and operates the hirobot graph: launcher, CLI, bag recorder/player, console."""
