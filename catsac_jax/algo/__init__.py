"""The pure algorithm: networks, distributions, losses, temperatures, curiosity models, the
replay buffer, Adam and the learner's `update` steps. No envs, no loop, no devices, no files."""
