"""The digital twin of the rig: the truth plant (`plant.RigModel`), its pressure regulators
(`actuation`), encoders and pressure sensors (`sensing`), the simulated tracker, the one
closed-loop tick every loop runs (`tick`), and the simulators built on it (`simulation`,
`multisection_sim`).

This package imports nothing: each module is imported by its own path, so that importing one
loads no other.
"""
