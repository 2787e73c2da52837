"""atari-dqn: DeepMind's Nature DQN and its successors on Atari 2600 games, in PyTorch."""

__version__ = "0.2.0"
