"""The random streams of a run, each named once. Every generator is keyed by the run's seed and a
stream of its own, so that no two of them draw alike and each can be reproduced alone."""

EXPLORATION_STREAM = 1  # training's ε draws and random actions: numpy default_rng([seed, 1])
EVAL_EPSILON_STREAM = 2  # an evaluation episode i's ε draws and random actions: default_rng([seed, 2, i])
EVAL_NOISE_STREAM = 4  # episode i's noisy-layer noise and IQN acting fractions: SeedSequence([seed, 4, i])
MINIBATCH_STREAM = 5  # PQN's split of each rollout into minibatches: numpy default_rng([seed, 5])
TRAINING_NOISE_OFFSET = 7_919  # training's noise and IQN fractions: torch Generator seeded seed + 7,919
PERIODIC_EVAL_STRIDE = 1_000_003  # the periodic evaluation at agent step t plays seed + 1,000,003 * (1 + t)


def periodic_eval_seed(seed: int, steps: int) -> int:
    """The evaluation seed of the periodic evaluation at `steps` agent steps: a fresh one each time."""
    return seed + PERIODIC_EVAL_STRIDE * (1 + steps)
