"""Hybrid Q-learning: the module, the loss (by hand and against Q* of a chain), the A* prior, recipes, registry."""

import pytest
import torch
from chain_mdp import GOAL, OBS, ChainEnv, chain_observation, q_star  # the shared test MDP
from scripts import load_recipe  # tests/scripts.py
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.data import Categorical
from torchrl.envs import Compose, TransformedEnv
from torchrl.modules import EGreedyModule, QValueModule
from torchrl.objectives import SoftUpdate

from guidedog.algorithms import available, get_algorithm
from guidedog.algorithms.hybrid_q import LOCAL_OBSERVATION, HybridQConfig, local_keys
from guidedog.envs import make_env, resolve_layout
from guidedog.envs.transforms import GridDiscretisation
from guidedog.modules import BoundedResidual, HybridQ, QTable, SelectFeatures, distance_prior, make_residual
from guidedog.objectives import HybridQLoss, TabularQLoss


def batch(states, actions, rewards, next_states, terminated, obs_size=OBS, seed=0):
    g = torch.Generator().manual_seed(seed)
    n = len(states)
    nxt = TensorDict(state=torch.tensor(next_states), observation=torch.randn(n, obs_size, generator=g),
                     reward=torch.tensor(rewards, dtype=torch.float32).unsqueeze(-1),
                     terminated=torch.tensor(terminated).unsqueeze(-1), batch_size=[n])
    nxt["done"] = nxt["terminated"].clone()
    return TensorDict(state=torch.tensor(states), observation=torch.randn(n, obs_size, generator=g),
                      action=torch.tensor(actions), next=nxt, batch_size=[n])


def test_zero_residual_is_the_table_and_composes_with_torchrl_modules():
    torch.manual_seed(0)
    q = HybridQ(num_states=6, observation_size=OBS, num_actions=2, hidden=(8,))
    q.init_table_from(torch.randn(6, 2))
    td = TensorDict(state=torch.tensor([0, 3, 5, 3]), observation=torch.randn(4, OBS), batch_size=[4])
    assert torch.equal(q(td.clone())["action_value"], q.table[td["state"]])  # zero last layer: pure tabular
    spec = Categorical(2, shape=(4,), dtype=torch.int64)
    greedy = TensorDictSequential(q, QValueModule(spec=Categorical(2, dtype=torch.int64)))
    out = greedy(td.clone())
    assert torch.equal(out["action"], q.table[td["state"]].argmax(-1))
    policy = TensorDictSequential(greedy, EGreedyModule(spec, eps_init=1.0, eps_end=1.0))
    acted = policy(td.clone())
    assert acted["action"].shape == (4,) and ((acted["action"] >= 0) & (acted["action"] < 2)).all()
    assert [n for n, _ in q.named_parameters()] and all(n.startswith("residual.") for n, _ in q.named_parameters())
    assert "qtable.table" in q.state_dict()


def test_one_call_moves_the_table_by_alpha_delta_and_grads_only_the_residual():
    torch.manual_seed(0)
    q = HybridQ(num_states=4, observation_size=OBS, num_actions=2, hidden=(8,))
    q.init_table_from(torch.tensor([[0.5, -1.0], [2.0, 1.0], [0.0, 3.0], [0.0, 0.0]]))
    with torch.no_grad():  # a non-zero residual, so the combined Q is really used
        for p in q.residual.parameters():
            p.normal_(0.0, 0.3)
    loss = HybridQLoss(q, gamma=0.9, alpha=0.5)
    updater = SoftUpdate(loss, tau=0.1)  # TorchRL's Polyak updater moves the loss's target parameters
    td = batch(states=[0, 1], actions=[1, 0], rewards=[1.0, -0.5], next_states=[2, 3], terminated=[False, True])
    before = q.table.clone()
    with torch.no_grad():
        f = q.residual(td["observation"])
        with loss.target_residual_params.to_module(q.residual):
            f_next = q.residual(td["next", "observation"])
        q_sa = before[[0, 1], [1, 0]] + f[[0, 1], [1, 0]]
        bootstrap = (before[[2, 3]] + f_next).max(-1).values
        y = torch.tensor([1.0, -0.5]) + 0.9 * torch.tensor([1.0, 0.0]) * bootstrap
        delta = y - q_sa
    out = loss(td)
    expected = before.clone()
    expected[0, 1] += 0.5 * delta[0]
    expected[1, 0] += 0.5 * delta[1]
    assert torch.allclose(q.table, expected, atol=1e-6)
    assert out["td_error_abs_mean"] == pytest.approx(delta.abs().mean().item(), abs=1e-6)
    assert out["loss_residual"].requires_grad and not out["loss_td"].requires_grad
    out["loss_residual"].backward()
    grads = [p.grad for p in q.residual.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads) and any(g.abs().sum() > 0 for g in grads)
    assert not q.table.requires_grad and q.table.grad is None
    target = loss.target_residual_params
    assert all(not t.requires_grad and t.grad is None for t in target.values(True, True))
    # the target copy moves by tau towards the online residual
    old = target.clone()
    with torch.no_grad():
        next(iter(q.residual.parameters())).add_(1.0)
    online = TensorDict.from_module(q.residual).detach().clone()
    updater.step()
    for key, t in target.items(True, True):
        assert torch.allclose(t, old[key] + 0.1 * (online[key] - old[key]), atol=1e-6), key
    assert any(not torch.equal(t, old[key]) for key, t in target.items(True, True))  # it moved
    # residual_weight 0 (before residual_starts): the table still learns, the network gets no gradient
    q.residual.zero_grad()
    loss.residual_weight = 0.0
    table_before = q.table.clone()
    loss(td)["loss_residual"].backward()
    assert not torch.equal(q.table, table_before)
    assert all(p.grad.abs().sum() == 0 for p in q.residual.parameters())


def test_bounded_residual_starts_at_zero_and_never_exceeds_its_bound():
    q = HybridQ(num_states=3, observation_size=5, num_actions=2, hidden=(8,), residual_bound=0.5)
    assert isinstance(q.residual, BoundedResidual)
    obs = torch.randn(64, 5) * 100
    assert torch.equal(q.residual(obs), torch.zeros(64, 2))  # zero-initialised: plain tabular Q at frame 0
    for p in q.residual.parameters():
        torch.nn.init.normal_(p, std=10.0)
    out = q.residual(obs)
    assert out.abs().max() <= 0.5 and out.abs().max() > 0.4  # saturates at the bound, not beyond
    small = torch.linspace(-1e-3, 1e-3, 7)
    assert torch.allclose(BoundedResidual(torch.nn.Identity(), 2.0)(small), small, atol=1e-9)  # identity near 0
    with pytest.raises(ValueError, match="bound"):
        BoundedResidual(torch.nn.Identity(), 0.0)


def train_on_chain(env, q, loss, steps=400, tau=0.05):
    """``steps`` random-action batches of the chain, each one loss call, one Adam step and (with a target copy)
    one ``SoftUpdate(tau)`` step; the last loss output."""
    optimizer = torch.optim.Adam(q.residual.parameters(), lr=1e-3)
    updater = SoftUpdate(loss, tau=tau) if loss.delay_residual else None
    td = env.reset()
    for _ in range(steps):
        td = env.rand_action(td)
        transitions, td = env.step_and_maybe_reset(td)
        out = loss(transitions)
        optimizer.zero_grad()
        out["loss_residual"].backward()
        optimizer.step()
        if updater is not None:
            updater.step()
    return out


@pytest.mark.parametrize(("target_tau", "bound"), [(0.05, 0.0), (None, 0.0), (0.05, 3.0)])
def test_converges_to_q_star_on_a_chain(target_tau, bound):
    torch.manual_seed(0)
    gamma = 0.9
    env = ChainEnv(num_envs=16)
    q = HybridQ(num_states=GOAL + 1, observation_size=OBS, num_actions=2, hidden=(16,), residual_bound=bound)
    loss = HybridQLoss(q, gamma=gamma, alpha=0.5, delay_residual=target_tau is not None)
    out = train_on_chain(env, q, loss, tau=target_tau)
    states = torch.arange(GOAL)
    values = q(TensorDict(state=states, observation=chain_observation(states), batch_size=[GOAL]))["action_value"]
    assert torch.allclose(values.detach(), q_star(gamma)[:GOAL], atol=1e-3), values
    assert out["residual_abs_mean"] > 0  # the network took part


def test_decoupled_table_is_tabular_q_and_the_residual_fits_what_it_leaves():
    torch.manual_seed(0)
    q = HybridQ(num_states=4, observation_size=OBS, num_actions=2, hidden=(8,))
    init = torch.tensor([[0.5, -1.0], [2.0, 1.0], [0.0, 3.0], [0.0, 0.0]])
    q.init_table_from(init)
    with torch.no_grad():
        for p in q.residual.parameters():
            p.normal_(0.0, 0.3)
    reference = QTable(4, 2)
    reference.init_from(init)
    td = batch(states=[0, 1, 0], actions=[1, 0, 1], rewards=[1.0, -0.5, 0.2], next_states=[2, 3, 1],
               terminated=[False, True, False])
    loss = HybridQLoss(q, gamma=0.9, alpha=0.5, delay_residual=False, coupling="decoupled")
    with torch.no_grad():
        y = torch.tensor([1.0, -0.5, 0.2]) + 0.9 * torch.tensor([1.0, 0.0, 1.0]) * init[[2, 3, 1]].max(-1).values
        wanted = y - init[[0, 1, 0], [1, 0, 1]]  # what the table leaves over
        f = q.residual(td["observation"])[[0, 1, 2], [1, 0, 1]]
    out = loss(td)
    TabularQLoss(reference, gamma=0.9, alpha=0.5)(td)
    assert torch.allclose(q.table, reference.table, atol=1e-6)  # the residual does not touch the table's update
    assert out["loss_residual"].item() == pytest.approx(torch.nn.functional.smooth_l1_loss(f, wanted).item(), abs=1e-6)
    decoupled = HybridQLoss(q, coupling="decoupled")  # nothing reads a target copy: the loss makes none
    assert not decoupled.delay_residual and "target_residual_params" not in dict(decoupled.named_children())
    with pytest.raises(RuntimeError, match="target parameters"):
        SoftUpdate(decoupled, tau=0.05)
    with pytest.raises(ValueError, match="coupling"):
        HybridQLoss(q, coupling="both")


@pytest.mark.parametrize("coupling", ["joint", "decoupled"])
def test_action_gap_lowers_the_target_by_beta_times_the_gap_of_the_value_it_is_for(coupling):
    """Advantage learning in the hybrid: a zero residual moves the table exactly as TabularQLoss(action_gap) does;
    a non-zero one enters the gap with joint coupling (the target is the hybrid's), not with decoupled."""
    init = torch.tensor([[0.5, -1.0], [2.0, 1.0], [0.0, 3.0], [0.0, 0.0]])
    td = batch(states=[0, 1, 2], actions=[1, 0, 0], rewards=[1.0, -0.5, 0.2], next_states=[2, 3, 1],
               terminated=[False, True, False])
    torch.manual_seed(0)
    q = HybridQ(num_states=4, observation_size=OBS, num_actions=2, hidden=(8,))
    q.init_table_from(init)
    reference, plain = QTable(4, 2), QTable(4, 2)
    reference.init_from(init)
    plain.init_from(init)
    HybridQLoss(q, gamma=0.9, alpha=0.5, delay_residual=False, coupling=coupling, action_gap=0.5)(td)
    TabularQLoss(reference, gamma=0.9, alpha=0.5, action_gap=0.5)(td)
    TabularQLoss(plain, gamma=0.9, alpha=0.5)(td)
    assert torch.allclose(q.table, reference.table, atol=1e-6)  # a zero residual: tabular advantage learning
    assert not torch.allclose(reference.table, plain.table)  # and the operator moved it

    q.init_table_from(init)
    with torch.no_grad():  # a non-zero residual
        for p in q.residual.parameters():
            p.normal_(0.0, 0.5)
        f = q.residual_values(TensorDict(observation=td["observation"], batch_size=[3]))
        f_next = q.residual_values(TensorDict(observation=td["next", "observation"], batch_size=[3]))
    joint = coupling == "joint"
    values = init[[0, 1, 2]] + (f if joint else 0.0)  # the value the target is for
    bootstrap = (init[[2, 3, 1]] + (f_next if joint else 0.0)).max(-1).values
    y = torch.tensor([1.0, -0.5, 0.2]) + 0.9 * torch.tensor([1.0, 0.0, 1.0]) * bootstrap
    taken = values[[0, 1, 2], [1, 0, 0]]
    y = y - 0.5 * (values.max(-1).values - taken)
    expected = init.clone()
    expected[[0, 1, 2], [1, 0, 0]] += 0.5 * (y - taken)
    HybridQLoss(q, gamma=0.9, alpha=0.5, delay_residual=False, coupling=coupling, action_gap=0.5)(td)
    assert torch.allclose(q.table, expected, atol=1e-5)
    with pytest.raises(ValueError, match="action_gap"):
        HybridQLoss(q, action_gap=1.0)


def table_and_residual_after_chain(coupling, bound):
    """Train a hybrid with ``coupling`` on the chain (gamma 0.9); its table, its residual per state, and Q*."""
    torch.manual_seed(0)
    q = HybridQ(num_states=GOAL + 1, observation_size=OBS, num_actions=2, hidden=(16,), residual_bound=bound)
    train_on_chain(ChainEnv(num_envs=16), q, HybridQLoss(q, gamma=0.9, alpha=0.5, delay_residual=False,
                                                         coupling=coupling))
    return q.table[:GOAL], q.residual(chain_observation(torch.arange(GOAL))), q_star(0.9)[:GOAL]


def test_decoupled_on_a_chain_reaches_q_star_with_a_residual_near_zero():
    table, residual, star = table_and_residual_after_chain("decoupled", 0.3)
    assert torch.allclose(table, star, atol=1e-3)  # the table alone is Q*
    assert residual.abs().max() < 0.05  # deterministic: nothing is left for the residual to explain


def test_advantage_table_is_tabular_q_and_the_residual_fits_the_sampled_advantage():
    torch.manual_seed(0)
    q = HybridQ(num_states=4, observation_size=OBS, num_actions=2, hidden=(8,))
    init = torch.tensor([[0.5, -1.0], [2.0, 1.0], [0.0, 3.0], [0.0, 0.0]])
    q.init_table_from(init)
    reference = QTable(4, 2)
    reference.init_from(init)
    td = batch(states=[0, 1, 0], actions=[1, 0, 1], rewards=[1.0, -0.5, 0.2], next_states=[2, 3, 1],
               terminated=[False, True, False])
    loss = HybridQLoss(q, gamma=0.9, alpha=0.5, coupling="advantage")
    assert not loss.delay_residual
    with torch.no_grad():
        y = torch.tensor([1.0, -0.5, 0.2]) + 0.9 * torch.tensor([1.0, 0.0, 1.0]) * init[[2, 3, 1]].max(-1).values
        wanted = y - init[[0, 1, 0]].max(-1).values  # y - V_T(s), not y - T[s, a]
    out = loss(td)  # a fresh residual is zero, so the loss is the Huber loss of the advantage itself
    TabularQLoss(reference, gamma=0.9, alpha=0.5)(td)
    assert torch.allclose(q.table, reference.table, atol=1e-6)
    assert out["loss_residual"].item() == pytest.approx(
        torch.nn.functional.smooth_l1_loss(torch.zeros(3), wanted).item(), abs=1e-6)


def test_next_action_hybrid_bootstraps_from_the_table_value_of_the_hybrid_greedy_action():
    q = HybridQ(num_states=3, observation_size=OBS, num_actions=2, hidden=(8,), residual_bound=5.0)
    init = torch.tensor([[0.0, 0.0], [2.0, 1.0], [0.0, 0.0]])
    q.init_table_from(init)
    last = [m for m in q.residual.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.bias.copy_(torch.tensor([0.0, 3.0]))  # f = (0, 3) everywhere: the hybrid prefers action 1
    td = batch(states=[0], actions=[0], rewards=[0.5], next_states=[1], terminated=[False])
    wanted = {"table": 0.5 + 0.9 * 2.0, "hybrid": 0.5 + 0.9 * 1.0}  # max T[s'] against T[s', argmax (T + f)]
    for next_action, y in wanted.items():
        q.init_table_from(init)
        HybridQLoss(q, gamma=0.9, alpha=1.0, coupling="advantage", next_action=next_action)(td.clone())
        assert q.table[0, 0].item() == pytest.approx(y)  # alpha 1: the table entry is the target
    with pytest.raises(ValueError, match="next_action"):
        HybridQLoss(q, coupling="joint", next_action="hybrid")
    with pytest.raises(ValueError, match="next_action"):
        HybridQLoss(q, coupling="advantage", next_action="policy")


def test_advantage_on_a_chain_learns_q_star_minus_v_star():
    table, residual, star = table_and_residual_after_chain("advantage", 2.0)
    assert torch.allclose(table, star, atol=1e-3)  # the table alone is still Q*
    advantage = star - star.max(-1, keepdim=True).values
    assert (residual - advantage).abs().max() < 0.1
    assert torch.equal((table + residual).argmax(-1), star.argmax(-1))  # it sharpens, never flips


def test_residual_on_local_features_ignores_the_others():
    torch.manual_seed(0)
    net = make_residual(10, 3, hidden=(8,), bound=0.5, features=[4, 5, 6, 7, 8, 9])
    for p in net.parameters():
        torch.nn.init.normal_(p)
    x = torch.randn(5, 10)
    moved = x.clone()
    moved[:, :4] += 3.0  # the place features (GPS, heading, ...)
    assert torch.equal(net(x), net(moved))
    moved[:, 6] += 3.0
    assert not torch.equal(net(x), net(moved))
    with pytest.raises(ValueError, match="outside"):
        make_residual(10, 3, features=[2, 12])
    with pytest.raises(ValueError, match="non-empty"):
        SelectFeatures([])


def test_astar_prior_orders_states_by_distance():
    layout = resolve_layout("dynamic")
    grid = GridDiscretisation.from_layout(layout, heading_bins=4)
    prior = distance_prior(layout, grid, scale=2.0)
    assert prior.shape == (grid.num_states,) and torch.isfinite(prior).all()
    goal_state = grid.encode(torch.tensor(layout.goal), torch.tensor([0]))
    assert prior[goal_state] == 0 and prior.max() == 0
    assert torch.equal(prior.view(-1, 4), prior.view(-1, 4)[:, :1].expand(-1, 4))  # heading bins share it
    distance = torch.tensor(layout.distance_map.copy())
    cells = [(int(r), int(c)) for r, c in torch.nonzero(torch.isfinite(distance))]
    by_distance = sorted(cells, key=lambda rc: distance[rc].item())
    values = [prior[grid.encode(torch.tensor(rc), torch.tensor([1]))].item() for rc in by_distance]
    assert all(a >= b for a, b in zip(values, values[1:]))  # farther never scores higher
    far = by_distance[-1]
    assert values[-1] == pytest.approx(-2.0 * distance[far].item() * layout.cell_size)
    q = HybridQ(grid.num_states, observation_size=OBS).init_table_from(prior)
    assert torch.equal(q.table[:, 0], prior) and torch.equal(q.table[:, 3], prior)
    # a grid that splits each maze cell 2 x 2: every sub-cell gets its maze cell's distance
    fine = GridDiscretisation.from_layout(layout, heading_bins=4, subdivisions=2)
    fine_prior = distance_prior(layout, fine, scale=2.0)
    sub = fine.encode(torch.tensor([2 * far[0] + 1, 2 * far[1]]), torch.tensor([1]))
    assert fine_prior.shape == (fine.num_states,) and fine_prior[sub].item() == pytest.approx(values[-1])
    with pytest.raises(ValueError, match="split evenly"):
        distance_prior(layout, GridDiscretisation(shape=(7, 7), heading_bins=4))



@pytest.mark.parametrize("overrides", [[], ["layout=simple"]])
def test_recipe_runs_end_to_end(overrides, tmp_path):
    recipe = load_recipe("hybrid_q_dynamic")
    summary = recipe.main(["num_envs=4", "time_limit=25", "eval_episodes=2", "progress=false", "media=false",
                           "total_frames=200", "residual_starts=0", f"run_dir={tmp_path}", *overrides]
                          ).hook_named("summary").summary
    assert summary["frames"] >= 200 and summary["algorithm"] == "hybrid_q"
    assert summary["layout"] == (overrides[0].split("=")[1] if overrides else "dynamic")
    for item in ("config.json", "episodes.csv", "evaluations.csv", "summary.json", "checkpoints/last.pt"):
        assert (tmp_path / item).exists(), item
    state = torch.load(tmp_path / "checkpoints" / "last.pt", weights_only=False)
    assert {"qtable", "residual", "residual_target", "explore"} <= set(state["modules"])
    assert state["modules"]["qtable"]["table"].abs().sum() > 0  # the table learnt
    assert summary["final_greedy_eval"]["episodes"] == 2


def test_registered():
    assert "hybrid_q" in available()


def _hybrid_env(cfg):
    layout = resolve_layout(cfg.layout)
    return TransformedEnv(make_env(layout, num_envs=2, seed=0), Compose(*get_algorithm("hybrid_q").transforms(cfg,
                                                                                                              layout)))


def test_residual_reads_the_local_keys_the_flat_observation_scaled():
    cfg = HybridQConfig(layout="simple", num_envs=2)
    env = _hybrid_env(cfg)
    assert local_keys(cfg) == ("lidar", "velocity", "gyro", "upright", "collision")
    td = env.rand_step(env.reset())
    place = sum(td[k].shape[-1] for k in ("gps", "heading", "goal_vector"))
    for root in (td, td["next"]):  # the same float32 numbers as the old slice of the flat vector
        assert torch.equal(root[LOCAL_OBSERVATION], root["observation"][..., place:])
    parts = get_algorithm("hybrid_q").build(cfg, env)
    qnet = parts.greedy[0]
    assert qnet.in_keys == ["state", LOCAL_OBSERVATION] and LOCAL_OBSERVATION in parts.loss.in_keys
    assert isinstance(parts.target_updater, SoftUpdate) and parts.target_updater.eps == pytest.approx(1 - 0.005)
    assert "residual_target" in parts.modules
    everything = get_algorithm("hybrid_q").build(HybridQConfig(layout="simple", residual_inputs="all",
                                                               target_tau=0.0), env)
    assert everything.greedy[0].in_keys == ["state", "observation"] and everything.target_updater is None
    # a config without GPS: the flat observation and the networks follow the keys
    no_gps = HybridQConfig(layout="simple", observation_keys=("heading", "goal_vector", "lidar", "collision"))
    env = _hybrid_env(no_gps)
    assert env.observation_spec["observation"].shape[-1] == 2 + 2 + 36 + 1
    assert env.observation_spec[LOCAL_OBSERVATION].shape[-1] == 36 + 1
    with pytest.raises(ValueError, match="local"):
        local_keys(HybridQConfig(observation_keys=("gps", "heading")))


@pytest.mark.parametrize("override", ["visit_steps=true", "consistent=true"])
def test_tabular_update_rules_the_hybrid_loss_does_not_apply_are_refused(override):
    """HybridQConfig inherits tabular q's keys; one its loss would ignore is a one-line error, not a silent no-op."""
    from guidedog.config import ConfigError, apply_overrides

    key = override.split("=")[0]
    assert getattr(apply_overrides(get_algorithm("q").config_cls(), [override]), key)  # tabular q takes it
    with pytest.raises(ConfigError, match=f"config key '{key}'.*only tabular q takes it"):
        apply_overrides(HybridQConfig(), [override])
