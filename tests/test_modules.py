"""QTable, Q-network and actor-critic: keys, shapes, parameter counts, and that TorchRL's losses accept them."""

import pytest
import torch
from scripts import ROOT, load_benchmark  # tests/scripts.py
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import EGreedyModule, QValueModule
from torchrl.objectives import ClipPPOLoss, DQNLoss, HardUpdate
from torchrl.objectives.value import GAE

from guidedog.algorithms import get_algorithm
from guidedog.envs import BASIC_MACROS, make_env, resolve_layout
from guidedog.modules import QTable, count_parameters, make_actor_critic, make_q_network, trunk_and_heads
from guidedog.training.updaters import OnPolicyUpdater

OBS = 50


class FakeEnv(EnvBase):
    """Specs shaped like the guide-dog env with its transforms (flat 50-dim observation, ``Categorical(BASIC_MACROS)``
    action) with random dynamics."""

    def __init__(self, num_envs: int = 3, obs_size: int = OBS, num_states: int = 7):
        super().__init__(batch_size=torch.Size([num_envs]))
        n = num_envs
        self.num_states = num_states
        self.observation_spec = Composite(
            observation=Unbounded(shape=(n, obs_size)),
            state=Categorical(num_states, shape=(n,), dtype=torch.int64),
            shape=(n,),
        )
        self.action_spec = Categorical(BASIC_MACROS, shape=(n,), dtype=torch.int64)
        self.reward_spec = Unbounded(shape=(n, 1))
        self.done_spec = Composite(
            {k: Categorical(2, shape=(n, 1), dtype=torch.bool) for k in ("done", "terminated", "truncated")},
            shape=(n,),
        )

    def _obs(self) -> TensorDict:
        return self.observation_spec.rand()

    def _reset(self, tensordict):
        out = self._obs()
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, tensordict):
        out = self._obs()
        out["reward"] = torch.randn(*self.batch_size, 1)
        terminated = torch.rand(*self.batch_size, 1) < 0.2
        out["terminated"] = terminated
        out["done"] = terminated.clone()
        out["truncated"] = torch.zeros_like(terminated)
        return out

    def _set_seed(self, seed):
        if seed is not None:
            torch.manual_seed(seed)


@pytest.fixture
def env():
    return FakeEnv()


# ---------------------------------------------------------------- QTable
def test_qtable_lookup_and_batch_shapes():
    q = QTable(6, 4, init=0.5)
    assert q.num_states == 6 and q.num_actions == 4
    assert torch.all(q.table == 0.5) and list(q.parameters()) == []
    q.init_from(torch.arange(24.0).reshape(6, 4))
    for shape in [(), (5,), (2, 3)]:
        state = torch.randint(0, 6, shape)
        td = q(TensorDict(state=state, batch_size=shape))
        assert td["action_value"].shape == (*shape, 4)
        assert torch.equal(td["action_value"], q.table[state])
    td = q(TensorDict(state=torch.tensor([[1], [2]]), batch_size=[2]))  # trailing singleton is squeezed
    assert td["action_value"].shape == (2, 4)
    with pytest.raises(TypeError):
        q(TensorDict(state=torch.zeros(2), batch_size=[2]))


def test_qtable_custom_keys_and_init_from():
    q = QTable(3, 2, in_key=("agent", "cell"), out_key="q")
    q.init_from([1.0, 2.0, 3.0])  # one value per state, broadcast over actions
    td = q(TensorDict({("agent", "cell"): torch.tensor([2, 0])}, batch_size=[2]))
    assert torch.equal(td["q"], torch.tensor([[3.0, 3.0], [1.0, 1.0]]))
    with pytest.raises(ValueError):
        q.init_from(torch.zeros(4, 2))


def test_qtable_state_dict_round_trip():
    q = QTable(5, 4)
    q.init_from(torch.randn(5, 4))
    sd = q.state_dict()
    assert list(sd) == ["table"]
    q2 = QTable(5, 4)
    q2.load_state_dict(sd)
    assert torch.equal(q2.table, q.table)


@pytest.mark.parametrize("spec_of", ["unbatched", "full"])
def test_qtable_with_qvalue_and_egreedy(env, spec_of):
    # A batched env's plain ``action_spec`` has shape (N,), which QValueModule takes as a per-sample shape:
    # give it ``action_spec_unbatched`` or the ``full_action_spec`` Composite instead.
    spec = env.action_spec_unbatched if spec_of == "unbatched" else env.full_action_spec
    q = QTable(env.num_states, 4).init_from(torch.randn(env.num_states, 4))
    greedy = TensorDictSequential(q, QValueModule(spec=spec))
    td = env.reset()

    explore = TensorDictSequential(greedy, EGreedyModule(spec, eps_init=0.0, eps_end=0.0))
    out = explore(td.clone())
    assert out["action"].dtype == torch.int64 and out["action"].shape == env.batch_size
    assert torch.equal(out["action"], q.table[td["state"]].argmax(-1))

    explore = TensorDictSequential(greedy, EGreedyModule(spec, eps_init=1.0, eps_end=1.0))
    torch.manual_seed(0)
    actions = torch.stack([explore(td.clone())["action"] for _ in range(200)])
    assert actions.dtype == torch.int64 and actions.min() >= 0 and actions.max() < 4
    assert set(actions.unique().tolist()) == {0, 1, 2, 3}  # random, not the greedy action
    env.rollout(3, explore)  # the env accepts what the policy writes


# ---------------------------------------------------------------- networks
def test_q_network_from_env(env):
    qnet = make_q_network(env)
    td = qnet(env.reset())
    assert td["action_value"].shape == (*env.batch_size, BASIC_MACROS)
    assert count_parameters(qnet) == 276_996  # the thesis's layer sizes on the default 50-dim observation
    assert count_parameters(make_q_network(33)) == 272_644  # the thesis's exact count at 33 inputs
    small = make_q_network(OBS, num_actions=3, hidden=(16,))
    assert count_parameters(small) == OBS * 16 + 16 + 16 * 3 + 3


def test_actor_critic_from_env(env):
    ac = make_actor_critic(env)
    assert count_parameters(ac) == 278_789  # the thesis's layer sizes on the default 50-dim observation
    assert count_parameters(make_actor_critic(33)) == 274_437
    td = ac(env.reset())
    assert td["state_value"].shape == (*env.batch_size, 1)
    assert td["action"].dtype == torch.int64 and td["action"].shape == env.batch_size
    assert td["action_log_prob"].shape == env.batch_size
    actor = ac.get_policy_operator()
    assert actor.log_prob_keys == ["action_log_prob"]
    td = env.reset().expand(100, *env.batch_size).clone()
    actions = actor(td)["action"]
    assert actions.min() >= 0 and actions.max() < 4
    log_probs = torch.log_softmax(td["logits"], -1).gather(-1, actions[..., None])[..., 0]
    assert torch.allclose(td["action_log_prob"], log_probs)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = actor(td.clone())
    assert torch.equal(det["action"], det["logits"].argmax(-1))
    critic = ac.get_value_operator()
    assert "action" not in critic(env.reset()).keys()


def test_actor_critic_sizes_configurable():
    ac = make_actor_critic(10, num_actions=4, shared=(8,), actor_hidden=(6,), critic_hidden=())
    assert count_parameters(ac) == (10 * 8 + 8) + (8 * 6 + 6 + 6 * 4 + 4) + (8 * 1 + 1)
    shared = ac.module[0].module
    assert all(p.data_ptr() in {q.data_ptr() for q in ac.get_policy_operator().parameters()}
               for p in shared.parameters())


def test_clip_ppo_and_gae_backward(env):
    torch.manual_seed(0)
    ac = make_actor_critic(env, shared=(64,), actor_hidden=(64,), critic_hidden=(64,))
    actor, critic = ac.get_policy_operator(), ac.get_value_operator()
    with torch.no_grad():
        rollout = env.rollout(8, actor, break_when_any_done=False)  # [N, T]
    assert "action_log_prob" in rollout.keys()
    GAE(gamma=0.99, lmbda=0.95, value_network=critic)(rollout)
    loss = ClipPPOLoss(actor, critic, entropy_coeff=0.01)
    assert loss.tensor_keys.sample_log_prob == "action_log_prob"
    out = loss(rollout)
    total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
    assert all(torch.isfinite(out[k]) for k in ("loss_objective", "loss_critic", "loss_entropy"))
    total.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in ac.parameters())


def _gradients(loss, batch, params, trunk=None) -> list[torch.Tensor]:
    for p in params:
        p.grad = None
    batch = batch.clone()
    if trunk is not None:
        batch = trunk(batch)
    out = loss(batch)
    (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
    return [torch.zeros_like(p) if p.grad is None else p.grad.clone() for p in params]


def test_the_trunk_run_once_takes_the_two_pass_losss_gradients(env):
    """ClipPPOLoss on the heads, the trunk run on the minibatch first: every parameter's gradient is the one of
    the loss on the whole actor and critic (which runs the trunk twice). Without the trunk run first, the heads
    read the collected (gradient-free) "hidden" and the trunk would learn nothing."""
    torch.manual_seed(0)
    ac = make_actor_critic(env, shared=(32, 32), actor_hidden=(16,), critic_hidden=(16,))
    with torch.no_grad():
        batch = env.rollout(8, ac.get_policy_operator(), break_when_any_done=False).reshape(-1)
        GAE(gamma=0.99, lmbda=0.95, value_network=ac.get_value_operator())(batch)
    params = list(ac.parameters())
    trunk, actor_head, critic_head = trunk_and_heads(ac)
    two_pass = _gradients(ClipPPOLoss(ac.get_policy_operator(), ac.get_value_operator(), entropy_coeff=0.01),
                          batch, params)
    heads = ClipPPOLoss(actor_head, critic_head, entropy_coeff=0.01)
    once = _gradients(heads, batch, params, trunk)
    for a, b in zip(two_pass, once, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)
    trunk_params = list(trunk.parameters())
    assert all(g.abs().sum() > 0 for g, p in zip(once, params, strict=True) if any(p is q for q in trunk_params))
    stale = _gradients(heads, batch, params)  # the trunk not run: its parameters get no gradient
    assert all(g.abs().sum() == 0 for g, p in zip(stale, params, strict=True) if any(p is q for q in trunk_params))


def test_ppos_update_moves_the_shared_trunk(env):
    """The library's PPO hands the trunk to the updater and every parameter to Adam: one update moves them all."""
    torch.manual_seed(0)
    algorithm = get_algorithm("ppo")
    parts = algorithm.build(algorithm.config_cls(shared=(32,), minibatch_size=8, epochs=1), env)
    loss_params = list(parts.loss.parameters())
    assert parts.trunk is not None and not any(p is q for p in parts.trunk.parameters() for q in loss_params)
    model = parts.modules["actor_critic"]
    with torch.no_grad():
        batch = env.rollout(8, parts.policy, break_when_any_done=False)
    before = [p.detach().clone() for p in model.parameters()]
    OnPolicyUpdater(parts).update(batch, batch.numel())
    assert all(not torch.equal(a, b) for a, b in zip(before, model.parameters(), strict=True))


def test_dqn_loss_backward(env):
    torch.manual_seed(0)
    spec = env.action_spec_unbatched
    qvalue = TensorDictSequential(make_q_network(env, hidden=(32, 32, 32)), QValueModule(spec=spec))
    loss = DQNLoss(qvalue, action_space=spec, delay_value=True)
    HardUpdate(loss, value_network_update_interval=10)
    with torch.no_grad():
        batch = env.rollout(4, qvalue, break_when_any_done=False)
    out = loss(batch)
    assert torch.isfinite(out["loss"])
    out["loss"].backward()
    assert all(p.grad is not None for p in qvalue.parameters())


@pytest.mark.parametrize("name", ["dqn", "ppo"])
def test_networks_follow_the_configs_observation_keys(name):
    """A config that drops GPS: the flat observation shrinks and the networks built from the env's specs follow."""
    algorithm = get_algorithm(name)
    sizes = {}
    for keys in (algorithm.config_cls().observation_keys, ("heading", "goal_vector", "lidar", "collision")):
        cfg = algorithm.config_cls(layout="simple", num_envs=2, observation_keys=keys)
        layout = resolve_layout(cfg.layout)
        env = TransformedEnv(make_env(layout, num_envs=2, seed=0), Compose(*algorithm.transforms(cfg, layout)))
        parts = algorithm.build(cfg, env)
        td = parts.greedy(env.reset())
        assert td["action"].shape == (2,)
        first = next(m for m in parts.greedy.modules() if isinstance(m, torch.nn.Linear))
        sizes[keys] = first.in_features
    assert list(sizes.values()) == [50, 2 + 2 + 36 + 1]


def test_the_update_benchmark_times_both_ways_and_they_take_the_same_steps(capsys):
    """benchmarks/ppo_update.py at a tiny size: both ways timed, and after the same minibatches the two copies of
    the weights still agree (the trunk run once is the same maths as the two-pass loss)."""
    bench = load_benchmark("ppo_update")
    bench.main(["--recipe", str(ROOT / "recipes" / "ppo_dynamic.py"), "--steps", "4", "--rounds", "1", "--set",
                "body=fast", "num_envs=4", "frames_per_batch=64", "minibatch_size=16", "--threads", "1", "2"])
    out = capsys.readouterr().out
    assert "trunk once (the library's)" in out and "ratio (once / twice)" in out
    assert "trunk once, 2 torch threads" in out and torch.get_num_threads() == 1
    drift = float(out.rsplit("largest weight difference after 4 steps each: ", 1)[1].split()[0])
    assert drift < 1e-5
