"""TabularQLoss: eq. (1) of the thesis, checked against the analytic Q* of a tiny chain and by hand."""

import math

import pytest
import torch
from chain_mdp import GOAL, ChainEnv, q_star  # the shared test MDP (tests/chain_mdp.py)
from tensordict import TensorDict

from guidedog.modules import QTable
from guidedog.objectives import TabularQLoss


def transition(state, action, reward, next_state, terminated=False, truncated=False, with_terminated=True):
    """A batch of one transition, with the flags shaped (1, 1) like an env's."""
    nxt = {"state": torch.tensor([next_state]), "reward": torch.tensor([[float(reward)]]),
           "done": torch.tensor([[terminated or truncated]]), "truncated": torch.tensor([[truncated]])}
    if with_terminated:
        nxt["terminated"] = torch.tensor([[terminated]])
    return TensorDict(state=torch.tensor([state]), action=torch.tensor([action]),
                      next=TensorDict(nxt, batch_size=[1]), batch_size=[1])


@pytest.mark.parametrize("duplicates", ["sequential", "mean"])
def test_converges_to_q_star_step_and_maybe_reset(duplicates):
    gamma = 0.9
    env = ChainEnv(num_envs=16)
    q = QTable(GOAL + 1, 2)
    loss = TabularQLoss(q, gamma=gamma, alpha=0.5, duplicates=duplicates)
    td = env.reset()
    for _ in range(300):
        td = env.rand_action(td)  # uniformly random behaviour policy
        transitions, td = env.step_and_maybe_reset(td)
        out = loss(transitions)
    assert set(out.keys()) == {"loss_td", "td_error_abs_mean"} and not out["loss_td"].requires_grad
    assert torch.allclose(q.table, q_star(gamma), atol=1e-2), q.table
    assert out["td_error_abs_mean"] < 1e-2


def test_converges_from_rollouts_with_duplicates():
    # Whole [N, T] rollouts in one call: each (s, a) appears dozens of times per batch.
    gamma = 0.8
    env = ChainEnv(num_envs=8, seed=1)
    q = QTable(GOAL + 1, 2)
    loss = TabularQLoss(q, gamma=gamma, alpha=0.3)
    for _ in range(40):
        batch = env.rollout(16, break_when_any_done=False)  # policy=None: random actions, auto-reset
        loss(batch)
    assert torch.allclose(q.table, q_star(gamma), atol=1e-2), q.table


def test_terminated_cuts_bootstrap_truncated_does_not():
    q = QTable(3, 2).init_from(torch.tensor([[0.0, 0.0], [0.0, 0.0], [5.0, 2.0]]))
    loss = TabularQLoss(q, gamma=0.5, alpha=1.0)
    loss(transition(0, 1, reward=1.0, next_state=2, truncated=True))  # time-out: bootstrap
    assert q.table[0, 1] == pytest.approx(1.0 + 0.5 * 5.0)
    loss(transition(1, 0, reward=1.0, next_state=2, terminated=True))  # real end: no bootstrap
    assert q.table[1, 0] == pytest.approx(1.0)
    # Without a "terminated" entry, "done" is used.
    loss(transition(0, 0, reward=0.0, next_state=2, terminated=True, with_terminated=False))
    assert q.table[0, 0] == 0.0
    loss(transition(1, 1, reward=0.0, next_state=2, with_terminated=False))
    assert q.table[1, 1] == pytest.approx(2.5)


def test_alpha_gamma_overrides_and_logged_error():
    q = QTable(2, 2).init_from(torch.tensor([[1.0, 0.0], [4.0, 2.0]]))
    loss = TabularQLoss(q, gamma=0.99, alpha=0.1)
    loss.alpha, loss.gamma = 0.5, 0.5  # a schedule assigns them between calls
    out = loss(transition(0, 0, reward=1.0, next_state=1))
    delta = 1.0 + 0.5 * 4.0 - 1.0
    assert q.table[0, 0] == pytest.approx(1.0 + 0.5 * delta)
    assert out["loss_td"] == pytest.approx(delta**2) and out["td_error_abs_mean"] == pytest.approx(delta)
    assert torch.equal(q.table[1], torch.tensor([4.0, 2.0]))


@pytest.mark.parametrize("duplicates, expected", [
    ("sequential", 1 - 0.75**3),  # three sequential eq. (1) updates with alpha 0.25 towards 1
    ("mean", 0.25),
    ("sum", 0.75),
])
def test_duplicate_semantics(duplicates, expected):
    q = QTable(2, 2)
    loss = TabularQLoss(q, gamma=0.9, alpha=0.25, duplicates=duplicates)
    one = transition(0, 1, reward=1.0, next_state=1, terminated=True)
    loss(torch.cat([one, one, one]))
    assert q.table[0, 1] == pytest.approx(expected)
    assert q.table.sum() == pytest.approx(expected)


def test_one_hot_actions_and_custom_keys():
    q = QTable(2, 3, in_key="cell")
    loss = TabularQLoss(q, gamma=0.9, alpha=1.0)
    loss.set_keys(state="cell")
    td = TensorDict(cell=torch.tensor([0]), action=torch.tensor([[0, 0, 1]]),
                    next=TensorDict(cell=torch.tensor([1]), reward=torch.tensor([[2.0]]),
                                    terminated=torch.tensor([[True]]), batch_size=[1]), batch_size=[1])
    loss(td)
    assert q.table[0, 2] == 2.0
    with pytest.raises(ValueError):
        TabularQLoss(q, duplicates="max")


@pytest.mark.parametrize("duplicates", ["sequential", "sum"])
def test_visit_steps_make_a_pair_the_mean_of_its_targets_until_the_schedule_is_larger(duplicates):
    q = QTable(3, 2, visits=True)
    loss = TabularQLoss(q, gamma=0.9, alpha=0.01, visit_steps=True, duplicates=duplicates)
    targets = [4.0, 2.0, 6.0]
    for target in targets:  # updates 1, 2, 3 of the pair: steps 1, 1/2, 1/3 (alpha 0.01 is smaller)
        loss(transition(0, 1, reward=target, next_state=2, terminated=True))
    assert q.table[0, 1] == pytest.approx(sum(targets) / 3)
    assert q.visits[0, 1] == 3 and q.visits.sum() == 3
    # three copies in one batch after those three: they move it by 3 / (3 + 3) of the error
    one = transition(0, 1, reward=10.0, next_state=2, terminated=True)
    loss(torch.cat([one, one, one]))
    assert q.table[0, 1] == pytest.approx(4.0 + 0.5 * (10.0 - 4.0))
    assert q.visits[0, 1] == 6
    # once the schedule's step is the larger, it is the step
    loss.alpha = 0.5
    loss(transition(0, 1, reward=1.0, next_state=2, terminated=True))
    assert q.table[0, 1] == pytest.approx(7.0 + 0.5 * (1.0 - 7.0))
    assert q.table[1:].abs().sum() == 0 and q.table[0, 0] == 0


def test_visit_steps_counts_load_and_need_a_counting_table():
    q = QTable(3, 2, visits=True)
    q.visits[1, 0] = 7
    restored = QTable(3, 2, visits=True)
    restored.load_state_dict(q.state_dict())
    assert restored.visits[1, 0] == 7
    old = QTable(3, 2).init_from(torch.ones(3, 2))  # a table saved before counts existed: zero counts
    restored.load_state_dict(old.state_dict())
    assert restored.visits.sum() == 0 and restored.table.sum() == 6
    assert "visits" not in QTable(3, 2).state_dict()
    with pytest.raises(ValueError, match="visits=True"):
        TabularQLoss(QTable(3, 2), visit_steps=True)


def test_with_visit_steps_it_still_converges_to_q_star():
    gamma = 0.9
    env = ChainEnv(num_envs=16)
    q = QTable(GOAL + 1, 2, visits=True)
    loss = TabularQLoss(q, gamma=gamma, alpha=0.3, visit_steps=True)  # the floor changes where it converges from
    td = env.reset()
    for _ in range(300):
        td = env.rand_action(td)
        transitions, td = env.step_and_maybe_reset(td)
        loss(transitions)
    assert torch.allclose(q.table, q_star(gamma), atol=5e-2), q.table


def test_obstacle_range_puts_the_lidar_bit_in_the_state_and_doubles_the_table():
    from guidedog.algorithms import get_algorithm
    from guidedog.config import ConfigError, apply_overrides
    from guidedog.envs import resolve_layout
    from guidedog.training.run import build_env

    algo = get_algorithm("q")
    layout = resolve_layout("simple")
    sizes = {}
    for value in ("0", "0.5"):
        cfg = apply_overrides(algo.config_cls(layout="simple", body="fast"), [f"obstacle_range={value}"])
        env = build_env(cfg, algo, layout, 2, 0, curriculum=False)
        td = env.rollout(5, break_when_any_done=False)
        sizes[value] = algo.build(cfg, env).modules["qtable"].num_states
        assert (("next", "obstacle_ahead") in td.keys(True)) == (value != "0")
        env.close()
    assert sizes["0.5"] == 2 * sizes["0"]
    with pytest.raises(ConfigError, match="obstacle_range"):
        apply_overrides(algo.config_cls(), ["obstacle_range=-1"])


def test_average_rate_keeps_an_exponential_average_that_the_greedy_reader_reads():
    from guidedog.modules import QTableAverage

    table = QTable(3, 2, average=True)
    loss = TabularQLoss(table, gamma=0.0, alpha=0.5, average_rate=0.25)
    expected = torch.zeros(3, 2)
    for reward in (4.0, 4.0, -8.0):
        loss(transition(0, 1, reward, 2))
        expected += 0.25 * (table.table - expected)  # after each update, towards the updated table
    assert table.table[0, 1].item() == pytest.approx(-2.5)  # 2, 3, then 3 + 0.5 (-8 - 3)
    assert torch.allclose(table.average, expected)
    td = TensorDict(state=torch.tensor([0, 1]), batch_size=[2])
    assert torch.allclose(QTableAverage(table)(td)["action_value"], expected[[0, 1]])
    assert torch.equal(table(td.clone())["action_value"], table.table[[0, 1]])  # the live table is unchanged
    with pytest.raises(ValueError, match="average=True"):
        TabularQLoss(QTable(3, 2), average_rate=0.1)
    with pytest.raises(ValueError, match="average=True"):
        QTableAverage(QTable(3, 2))


def test_the_average_round_trips_and_old_tables_load_with_it_equal_to_the_table():
    table = QTable(3, 2, average=True)
    table.table.fill_(1.0)
    table.average.fill_(0.5)
    copy = QTable(3, 2, average=True)
    copy.load_state_dict(table.state_dict())
    assert torch.equal(copy.average, table.average)
    old = QTable(3, 2).init_from(torch.arange(6.0).reshape(3, 2))
    copy.load_state_dict(old.state_dict())  # saved before averages existed
    assert torch.equal(copy.average, old.table) and torch.equal(copy.table, old.table)


def test_average_frames_makes_the_greedy_policy_read_the_average_and_only_for_q():
    from guidedog.algorithms import get_algorithm
    from guidedog.algorithms.q import average_rate
    from guidedog.config import ConfigError, apply_overrides
    from guidedog.envs import resolve_layout
    from guidedog.modules import QTableAverage
    from guidedog.training.run import build_env

    algo = get_algorithm("q")
    cfg = apply_overrides(algo.config_cls(layout="simple", body="fast"), ["average_frames=20000"])
    # 32 frames a batch, 1 online + 4 replayed updates: forgets 1/e over 20k frames = 3125 updates
    assert average_rate(cfg) == pytest.approx(1 - math.exp(-1 / 3125))
    assert average_rate(algo.config_cls()) == 0.0
    two = apply_overrides(algo.config_cls(layout="simple", body="fast"), ["average_frames=20000", "num_workers=2"])
    assert average_rate(two) == pytest.approx(1 - math.exp(-2 / 3125))  # two processes: 64 frames a batch
    env = build_env(cfg, algo, resolve_layout("simple"), 2, 0, curriculum=False)
    parts = algo.build(cfg, env)
    assert isinstance(parts.greedy[0], QTableAverage) and parts.loss.average_rate == average_rate(cfg)
    table = parts.modules["qtable"]
    table.table[:, 0] = 1.0  # the live table prefers action 0, its average (still zeros + a tie-break) does not
    table.average[:, 3] = 1.0
    td = env.reset()

    def actions(policy):
        action = policy(td.clone())["action"]
        return action.argmax(-1) if action.ndim == 2 else action

    assert (actions(parts.greedy) == 3).all()
    parts.modules["explore"].eps.fill_(0.0)
    assert (actions(parts.policy) == 0).all()
    env.close()
    with pytest.raises(ConfigError, match="average_frames"):
        apply_overrides(get_algorithm("hybrid_q").config_cls(), ["average_frames=1000"])


def test_consistent_operator_values_a_self_loop_by_itself():
    # State 0: action 0 (WAIT) stays, reward -1; leaving is worth 5 in the table. Plain Q-learning values WAIT at
    # -1 + gamma * 5 (it borrows the value of leaving); the consistent operator at -1 / (1 - gamma).
    gamma = 0.5
    plain = QTable(2, 2).init_from(torch.tensor([[0.0, 5.0], [0.0, 0.0]]))
    consistent = QTable(2, 2).init_from(torch.tensor([[0.0, 5.0], [0.0, 0.0]]))
    plain_loss = TabularQLoss(plain, gamma=gamma, alpha=1.0)
    consistent_loss = TabularQLoss(consistent, gamma=gamma, alpha=1.0, consistent=True)
    for _ in range(60):
        plain_loss(transition(0, 0, reward=-1.0, next_state=0))
        consistent_loss(transition(0, 0, reward=-1.0, next_state=0))
    assert plain.table[0, 0] == pytest.approx(-1.0 + gamma * 5.0)
    assert consistent.table[0, 0] == pytest.approx(-1.0 / (1.0 - gamma))
    consistent_loss(transition(0, 0, reward=-1.0, next_state=1))  # leaving the state: the usual max bootstrap
    assert consistent.table[0, 0] == pytest.approx(-1.0)


def test_advantage_learning_keeps_the_greedy_policy_and_widens_the_gap():
    # On the chain, from random behaviour: the same argmax as Q*, and every gap 1 / (1 - beta) times Q*'s.
    gamma, beta = 0.8, 0.5
    env = ChainEnv(num_envs=8, seed=1)
    q = QTable(GOAL + 1, 2)
    loss = TabularQLoss(q, gamma=gamma, alpha=0.3, action_gap=beta)
    for _ in range(80):
        loss(env.rollout(16, break_when_any_done=False))
    star = q_star(gamma)
    live = slice(0, GOAL)  # the goal state is terminal: never updated
    assert torch.equal(q.table[live].argmax(-1), star[live].argmax(-1))
    gap = q.table[live].max(-1).values - q.table[live].min(-1).values
    star_gap = star[live].max(-1).values - star[live].min(-1).values
    assert torch.allclose(gap, star_gap / (1.0 - beta), atol=2e-2), (gap, star_gap)
    with pytest.raises(ValueError, match="action_gap"):
        TabularQLoss(q, action_gap=1.0)
    with pytest.raises(ValueError, match="together"):
        TabularQLoss(q, consistent=True, action_gap=beta)


def test_q_config_refuses_the_consistent_operator_on_n_step_transitions():
    from guidedog.algorithms.q import QConfig
    from guidedog.config import ConfigError, apply_overrides

    assert apply_overrides(QConfig(), ["consistent=true"]).consistent
    assert apply_overrides(QConfig(), ["action_gap=0.9"]).action_gap == 0.9
    with pytest.raises(ConfigError, match="action_gap"):  # together they diverge
        apply_overrides(QConfig(), ["consistent=true", "action_gap=0.5"])
    with pytest.raises(ConfigError, match="consistent"):
        apply_overrides(QConfig(), ["consistent=true", "n_steps=3"])
    with pytest.raises(ConfigError, match="action_gap"):
        apply_overrides(QConfig(), ["action_gap=1"])
