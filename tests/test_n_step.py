"""n-step transitions (NStepTransitions) and the tabular Q-learner's n-step targets."""

import pytest
import torch
from chain_mdp import GOAL, ChainEnv
from tensordict import TensorDict

from guidedog.collectors.n_step import NStepTransitions
from guidedog.modules import QTable
from guidedog.objectives import TabularQLoss

T = 7


def stream(num_envs: int = 2) -> TensorDict:
    """``[num_envs, T]`` steps: state ``10 t``, reward ``t + 1``; env 0's episode terminates at t = 2 and env 1's
    is cut by a time-out (truncated, not terminated) at t = 4; the step after an end starts a new episode."""
    t = torch.arange(T).expand(num_envs, T)
    terminated = torch.zeros(num_envs, T, 1, dtype=torch.bool)
    truncated = torch.zeros_like(terminated)
    terminated[0, 2] = True
    truncated[1, 4] = True
    following = TensorDict(state=10 * t + 1, reward=(t + 1).float().unsqueeze(-1), terminated=terminated,
                           truncated=truncated, done=terminated | truncated, batch_size=[num_envs, T])
    return TensorDict(state=10 * t, action=torch.zeros(num_envs, T, dtype=torch.long), next=following,
                      batch_size=[num_envs, T])


def expected(n: int, gamma: float, env: int, t: int, end: int) -> tuple[float, int, float, bool]:
    """Reward sum, next state, discount and terminated of the n-step transition from step ``t`` (episode ends at
    step ``end``)."""
    last = min(t + n - 1, end if end >= t else T)
    reward = sum(gamma ** (i - t) * (i + 1) for i in range(t, last + 1))
    return reward, 10 * last + 1, gamma ** (last - t + 1), env == 0 and last == 2


@pytest.mark.parametrize("split", [1, 3, T])
def test_windows_sum_the_discounted_rewards_and_stop_at_an_episode_end(split):
    n, gamma = 3, 0.5
    window = NStepTransitions(n, gamma)
    data = stream()
    outs = [window(data[:, i:i + split]) for i in range(0, T, split)]
    out = torch.cat([o for o in outs if o is not None], -1)
    assert out.shape == (2, T - n)  # the last n steps wait for their windows to complete
    assert (outs[0] is None) == (split <= n)  # a batch of n steps or fewer only fills the window
    for env, end in ((0, 2), (1, 4)):
        for t in range(T - n):
            reward, next_state, discount, terminated = expected(n, gamma, env, t, end)
            assert out[env, t]["next", "reward"].item() == pytest.approx(reward), (env, t)
            assert out[env, t]["next", "state"].item() == next_state, (env, t)
            assert out[env, t]["gamma"].item() == pytest.approx(discount), (env, t)
            assert out[env, t]["next", "terminated"].item() == terminated, (env, t)
    # a time-out window keeps its bootstrap: env 1's step 3 ends at the truncation, terminated stays False
    assert out[1, 3]["next", "truncated"].item() and not out[1, 3]["next", "terminated"].item()


def test_the_window_round_trips_through_its_state_dict():
    data = stream()
    one = NStepTransitions(3, 0.9)
    for i in range(4):
        one(data[:, i:i + 1])
    two = NStepTransitions(3, 0.9)
    two.load_state_dict(one.state_dict())
    assert (one(data[:, 4:5]) == two(data[:, 4:5])).all()


def test_n_steps_must_be_a_positive_int():
    with pytest.raises(ValueError, match="n_steps"):
        NStepTransitions(0, 0.9)


def test_the_loss_bootstraps_with_each_transitions_own_discount():
    q = QTable(3, 1).init_from(torch.tensor([[0.0], [0.0], [4.0]]))
    loss = TabularQLoss(q, gamma=0.9, alpha=1.0)
    batch = TensorDict(state=torch.tensor([0, 1]), action=torch.tensor([0, 0]), gamma=torch.tensor([[0.25], [0.5]]),
                       next=TensorDict(state=torch.tensor([2, 2]), reward=torch.tensor([[1.0], [2.0]]),
                                       terminated=torch.tensor([[False], [False]]), batch_size=[2]),
                       batch_size=[2])
    loss(batch)
    assert q.table[:2, 0].tolist() == pytest.approx([1.0 + 0.25 * 4.0, 2.0 + 0.5 * 4.0])


def test_n_step_q_learns_the_chain_under_its_own_greedy_policy():
    """With a greedy behaviour policy the n-step target is Q*'s: the chain is solved (always right)."""
    gamma, env = 0.9, ChainEnv(num_envs=8)
    q = QTable(GOAL + 1, 2)
    loss = TabularQLoss(q, gamma=gamma, alpha=0.5)
    window = NStepTransitions(3, gamma)
    td = env.reset()
    for i in range(400):
        td = env.rand_action(td)
        if i > 200:  # then act greedily on the table
            td["action"] = q.table[td["state"]].argmax(-1)
        transitions, td = env.step_and_maybe_reset(td)
        out = window(transitions.unsqueeze(-1))
        if out is not None:
            loss(out)
    assert (q.table[:GOAL].argmax(-1) == 1).all()
    right = torch.tensor([gamma ** (GOAL - 1 - s) for s in range(GOAL)])  # 1 paid on entering GOAL
    assert torch.allclose(q.table[:GOAL, 1], right, atol=1e-2), q.table


def test_q_trains_with_n_steps_saves_its_window_and_hybrid_q_says_it_cannot(tmp_path):
    from guidedog.algorithms import get_algorithm
    from guidedog.config import ConfigError, apply_overrides
    from guidedog.training import train
    from guidedog.training.checkpoint import load_checkpoint

    summary = train("q", layout="simple", n_steps=4, total_frames=64, num_envs=4, time_limit=10, eval_every=0,
                    eval_episodes=1, progress=False, media=False, run_dir=str(tmp_path))
    assert summary["frames"] == 64
    state = load_checkpoint(tmp_path)
    window = state["updater"]["n_step"]["window"]
    assert window.shape == (4, 4) and state["modules"]["qtable"]["table"].abs().sum() > 0  # it learnt
    with pytest.raises(ConfigError, match="n_steps"):
        apply_overrides(get_algorithm("hybrid_q").config_cls(), ["n_steps=2"])
