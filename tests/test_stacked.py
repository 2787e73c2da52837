"""A seed batch's update (atari_dqn.learning.stacked): S agents stacked, one vmapped update, equal to
the S separate updates of the same minibatches, for every agent family."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from atari_dqn.config import make_config
from atari_dqn.learning.agent import Agent
from atari_dqn.learning.replay import Batch
from atari_dqn.learning.stacked import StackedAgents, clip_per_seed

CPU = torch.device("cpu")
SEEDS = 3
# every family of the presets: the target rules, the heads, the value heads, the samplers' weights,
# Adam and RMSProp, clipped and unclipped gradients, the three torsos, LayerNorm
FAMILIES = {
    "nature": {}, "double": {}, "dueling": {}, "noisy": {}, "prioritized": {}, "c51": {}, "qrdqn": {},
    "iqn": {}, "mdqn": {}, "rainbow": {}, "der": {}, "minatar-dqn": {}, "revisiting-rainbow": {},
    "nature+layernorm": {"layer_norm": "channels", "max_grad_norm": 0.1},  # clipping bites
}


def family_config(name: str, seed: int = 0):
    preset, _, _ = name.partition("+")
    values = {"precision": "fp32", "batch_size": 4, "seed": seed, **FAMILIES[name]}
    if preset in ("nature", "double", "dueling", "noisy", "prioritized", "c51", "qrdqn", "iqn", "mdqn"):
        values["history_frames"] = 2  # a smaller input, the same network
    return make_config(preset, values)


def batches(config, num_actions: int, seed: int, weighted: bool) -> list[Batch]:
    rng = np.random.default_rng(seed)
    shape = (config.batch_size, config.history_frames, *config.frame_shape)
    high = 2 if config.torso.startswith("minatar") else 256
    out = []
    for _ in range(SEEDS):
        b = config.batch_size
        out.append(Batch(states=rng.integers(0, high, shape, dtype=np.uint8),
                         actions=rng.integers(0, num_actions, b),
                         returns=rng.normal(size=b) * 2, discounts=rng.choice([0.0, 0.99, 0.99**3], b),
                         next_states=rng.integers(0, high, shape, dtype=np.uint8),
                         streams=np.zeros(b, np.int64), slots=np.zeros(b, np.int64),
                         weights=rng.uniform(0.2, 1.0, b) if weighted else None))
    return out


@pytest.mark.parametrize("family", list(FAMILIES))
def test_one_batched_update_is_the_separate_updates_of_each_seed(family, float64):
    num_actions = 4
    agents = [Agent(num_actions, family_config(family, seed), CPU) for seed in range(SEEDS)]
    alone = copy.deepcopy(agents)
    stacked = StackedAgents(agents)
    weighted = family_config(family).replay == "prioritized"
    for update in range(3):
        minibatches = batches(agents[0].config, num_actions, update, weighted)
        learned = stacked.learn(minibatches)
        for s, agent in enumerate(alone):
            one = agent.learn(minibatches[s])
            for name, a, b in zip(one._fields, one, learned):
                torch.testing.assert_close(b[s], a, rtol=0, atol=1e-10, msg=f"{family}: {name} of seed {s}")
        if update == 1:
            stacked.sync_targets()
            for agent in alone:
                agent.sync_target()
    for s, (agent, single) in enumerate(zip(agents, alone)):
        for network in ("online", "target"):
            mine, theirs = getattr(agent, network).state_dict(), getattr(single, network).state_dict()
            for key in theirs:
                torch.testing.assert_close(mine[key], theirs[key], rtol=0, atol=1e-10,
                                           msg=f"{family}: {network}.{key} of seed {s}")
        # the generators drew the same numbers (noisy nets, IQN)
        assert torch.equal(agent.generator.get_state(), single.generator.get_state())
    # each seed's own optimizer, written from the stack, is the single agent's
    stacked.unstack_optimizers()
    for agent, single in zip(agents, alone):
        for p, q in zip(agent.online.parameters(), single.online.parameters()):
            for key, value in single.optimizer.state[q].items():
                torch.testing.assert_close(agent.optimizer.state[p][key], value, rtol=0, atol=1e-10)


def test_the_seeds_start_from_their_own_initialisations_and_stay_apart(float64):
    agents = [Agent(4, family_config("minatar-dqn", seed), CPU) for seed in range(SEEDS)]
    first = [next(a.online.parameters()).clone() for a in agents]
    assert not torch.equal(first[0], first[1])
    stacked = StackedAgents(agents)
    for s, a in enumerate(agents):  # each agent's network now reads its slice of the stack
        p = next(a.online.parameters())
        assert torch.equal(p, first[s]) and p.data_ptr() == next(iter(stacked.params.values()))[s].data_ptr()


def test_a_resumed_stack_takes_each_seeds_optimizer_state_and_continues_as_before(float64):
    config = family_config("der")
    agents = [Agent(4, family_config("der", s), CPU) for s in range(SEEDS)]
    stacked = StackedAgents(agents)
    for update in range(2):
        stacked.learn(batches(config, 4, update, False))
    stacked.unstack_optimizers()
    states = [copy.deepcopy(a.state_dict()) for a in agents]
    again = [Agent(4, family_config("der", s), CPU) for s in range(SEEDS)]
    for agent, state in zip(again, states):
        agent.load_state_dict(state)
    restacked = StackedAgents(again)
    minibatches = batches(config, 4, 7, False)
    a, b = stacked.learn(minibatches), restacked.learn(minibatches)
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    for p, q in zip(stacked.params.values(), restacked.params.values()):
        assert torch.equal(p, q)


def test_each_seeds_gradient_is_clipped_to_its_own_norm():
    grads = [torch.tensor([[3.0, 0.0], [0.3, 0.0]]), torch.tensor([[4.0], [0.4]])]  # norms 5 and 0.5
    clip_per_seed(grads, 1.0)
    torch.testing.assert_close(grads[0], torch.tensor([[0.6, 0.0], [0.3, 0.0]]), atol=1e-6, rtol=0)
    torch.testing.assert_close(grads[1], torch.tensor([[0.8], [0.4]]), atol=1e-6, rtol=0)


def test_agents_of_different_configs_are_refused():
    with pytest.raises(ValueError, match="share their config"):
        StackedAgents([Agent(4, family_config("minatar-dqn", 0), CPU),
                       Agent(4, family_config("minatar-dqn", 1).replace(learning_rate=1.0), CPU)])


@pytest.mark.parametrize("family", ["minatar-dqn", "der"])
def test_in_float32_the_batch_stays_within_rounding_of_the_separate_updates(family):
    """float32 sums the batched products (one bmm for S seeds) in another order than S separate mm:
    each weight may differ by a few float32 ulps per update (2^-24 relative, about 6e-8, through the
    dozen operations of a forward and backward). After 5 updates at these learning rates the weights
    (of size about 0.1) agree to 1e-6, 10 to 100 ulps; a wrong update differs by the step itself, lr
    times a normalised gradient: above 1e-5 for every seed."""
    num_actions = 4
    configs = [family_config(family, seed) for seed in range(SEEDS)]
    agents = [Agent(num_actions, c, CPU) for c in configs]
    alone = copy.deepcopy(agents)
    stacked = StackedAgents(agents)
    for update in range(5):
        minibatches = batches(configs[0], num_actions, update, False)
        for b in minibatches:
            b.returns, b.discounts = b.returns.astype(np.float32), b.discounts.astype(np.float32)
        stacked.learn(minibatches)
        for s, agent in enumerate(alone):
            agent.learn(minibatches[s])
    for agent, single in zip(agents, alone):
        for p, q in zip(agent.online.parameters(), single.online.parameters()):
            torch.testing.assert_close(p, q, rtol=0, atol=1e-6)
