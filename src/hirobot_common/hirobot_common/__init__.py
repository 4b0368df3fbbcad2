"""Shared runtime of the hirobot nodes. Importable without a running ROS graph."""
