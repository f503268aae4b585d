"""The simulated arm: firmware side of the protocol, a world of meshes, an error model."""
