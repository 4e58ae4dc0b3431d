"""The policy a drone ships: named arrays in one .npz and their numpy forward pass (no torch).

Below both the drone processes (`agent/`) and the learner (`coordinator/`), which export and
read the same files.
"""
