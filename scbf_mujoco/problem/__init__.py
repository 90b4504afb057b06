"""The problem: scenario files (the TOML schema, validated into frozen dataclasses), generated
obstacle layouts, the reference, the RL stage cost (27), and files written whole. The ground
floor: it imports no other room."""
