"""swarm_rl.rigs: the hardware backend (tracking, laser output, rig env, emulator)."""
