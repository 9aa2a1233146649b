"""Other projects' policies under FASTER: :mod:`faster.integrations.lerobot` (LeRobot's pi05 and SmolVLA)."""
