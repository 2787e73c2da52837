"""atari-dqn: DeepMind's Nature DQN and its successors on Atari 2600 games, in PyTorch.

The Python API is `atari_dqn.api` (`from atari_dqn import api`): make a config, train, resume,
load a policy, evaluate. This package module imports nothing else, so that the command's quick
subcommands do not pay for importing torch.
"""

__version__ = "0.2.0"
