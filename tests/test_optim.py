"""FlatAdam against torch.optim.Adam, on Warp's CPU device."""

import copy

import pytest
import torch

from diayn_warp.diayn.optim import FlatAdam, FlatParameters
from tests.run_configs import small_agent, small_agent_batch


def _net(seed: int) -> torch.nn.Sequential:
  torch.manual_seed(seed)
  # odd sizes: parameters land at padded offsets, and a 0-dim parameter rides along
  net = torch.nn.Sequential(torch.nn.Linear(7, 33), torch.nn.Tanh(), torch.nn.Linear(33, 5))
  net.register_parameter("scale", torch.nn.Parameter(torch.tensor(0.7)))
  return net


def _loss(net, x):
  return ((net(x) * net.scale) ** 2).mean()


def _train(net, opt, steps, seed=1):
  g = torch.Generator().manual_seed(seed)
  for _ in range(steps):
    x = torch.randn(64, 7, generator=g)
    opt.zero_grad()
    _loss(net, x).backward()
    opt.step()


def _max_diff(a, b) -> float:
  return max((p - q).abs().max().item() for p, q in zip(a.parameters(), b.parameters()))


@pytest.mark.parametrize("warp_kernel", [True, False], ids=["warp-kernels", "torch-ops"])
def test_flat_adam_takes_torch_adams_steps(warp_kernel):
  ours, ref = _net(0), _net(0)
  opt = FlatAdam(ours.parameters(), lr=1e-2, betas=(0.8, 0.99), eps=1e-6, warp_kernel=warp_kernel)
  ref_opt = torch.optim.Adam(ref.parameters(), lr=1e-2, betas=(0.8, 0.99), eps=1e-6)
  start = [p.clone() for p in ref.parameters()]
  _train(ours, opt, 20)
  _train(ref, ref_opt, 20)
  moved = max((p - s).abs().max().item() for p, s in zip(ref.parameters(), start))
  assert moved > 0.05  # 20 steps of lr 1e-2
  assert _max_diff(ours, ref) < 2e-6
  assert float(opt.state[ours[0].weight]["step"]) == 20.0
  for p, q in zip(ours.parameters(), ref.parameters()):
    for key in ("exp_avg", "exp_avg_sq"):
      assert torch.allclose(opt.state[p][key], ref_opt.state[q][key], rtol=1e-5, atol=1e-9), key


def test_flat_adam_state_loads_into_torch_adam_and_back():
  ours, ref = _net(0), _net(0)
  opt = FlatAdam(ours.parameters(), lr=1e-2)
  _train(ours, opt, 5)
  # FlatAdam's state_dict continues in torch's Adam, and torch's continues in FlatAdam
  ref.load_state_dict(ours.state_dict())
  ref_opt = torch.optim.Adam(ref.parameters(), lr=1e-2)
  ref_opt.load_state_dict(opt.state_dict())
  _train(ours, opt, 5, seed=2)
  _train(ref, ref_opt, 5, seed=2)
  assert _max_diff(ours, ref) < 2e-6
  again = _net(3)
  again.load_state_dict(ref.state_dict())
  again_opt = FlatAdam(again.parameters(), lr=1e-2, warp_kernel=True)
  again_opt.load_state_dict(ref_opt.state_dict())
  assert float(again_opt.state[again[2].bias]["step"]) == 10.0
  _train(again, again_opt, 3, seed=4)
  _train(ref, ref_opt, 3, seed=4)
  assert _max_diff(again, ref) < 2e-6


def test_flat_parameters_are_views_that_module_loading_writes_through():
  net = _net(0)
  flat = FlatParameters(net.parameters())
  # every parameter starts on a 64-element boundary of the one buffer
  assert all(p.data_ptr() == flat.buffer.data_ptr() + 4 * o for p, o in zip(net.parameters(), flat.offsets))
  assert all(o % 64 == 0 for o in flat.offsets)
  # scale (1), 0.weight (231), 0.bias (33), 2.weight (165), 2.bias (5), each padded to 64
  assert [p.numel() for p in net.parameters()] == [1, 231, 33, 165, 5]
  assert flat.offsets == [0, 64, 320, 384, 576] and flat.buffer.numel() == 640
  other = _net(5)
  net.load_state_dict(other.state_dict())
  assert torch.equal(flat.views(flat.buffer)[3], other[2].weight.detach())
  assert torch.equal(flat.buffer[64 + 231 : 320], torch.zeros(25))  # padding stays zero
  flat.check_bound()
  net.double()  # replaces every parameter's data
  with pytest.raises(RuntimeError, match="no longer live in their flat buffer"):
    flat.check_bound()


def test_agent_target_critic_follows_by_polyak_averaging():
  agent = small_agent(tau=0.1)
  with torch.no_grad():
    for p in agent.critic_target.parameters():
      p.add_(0.5)  # target and critic apart, so the average shows
  before = [p.clone() for p in agent.critic_target.parameters()]
  batch, _ = small_agent_batch(0, noise=False)
  agent.update(batch)
  for old, target, online in zip(before, agent.critic_target.parameters(), agent.critic.parameters()):
    assert torch.allclose(target, 0.9 * old + 0.1 * online, atol=1e-6)
  with pytest.raises(RuntimeError, match="flat buffer"):
    agent.critic.bias_1.data = agent.critic.bias_1.data.clone()  # a parameter moved out of the buffer
    agent.update(batch)


def test_agent_trains_alike_with_the_cuda_default_warp_kernels():
  """The agent's optimizers on the Warp kernels (CUDA's default) train like the CPU's torch path."""
  kernels, ops = small_agent(warp_kernel=True, autotune_alpha=True), small_agent(warp_kernel=False, autotune_alpha=True)
  start = [p.clone() for p in ops.parameters()]
  batch, _ = small_agent_batch(0, noise=False)
  for i in range(5):
    torch.manual_seed(i)
    kernels.update(batch)
    torch.manual_seed(i)
    ops.update(batch)
  assert (
    max((p - s).abs().max().item() for p, s in zip(ops.parameters(), start)) > 1e-3
  )  # 5 steps of lr 3e-4 moved them
  assert max((p - q).abs().max().item() for p, q in zip(kernels.parameters(), ops.parameters())) < 1e-5
  assert float(kernels.critic_opt.state[kernels.critic.weight_0]["step"]) == 5.0


def test_checkpoints_of_torch_adam_resume_into_the_agents_flat_adam():
  """Checkpoints written before FlatAdam hold torch.optim.Adam states (fused, capturable groups,
  one step tensor per parameter): agent.load_optimizer_state takes them and the next step is the
  one torch's Adam would have taken."""
  agent = small_agent(autotune_alpha=True)
  g = torch.Generator().manual_seed(1)
  old, refs, state = {}, {}, {}
  for name, module in (
    ("actor", agent.actor),
    ("critic", agent.critic),
    ("disc", agent.discriminator),
    ("alpha", None),
  ):
    params = [agent.log_alpha] if module is None else list(module.parameters())
    refs[name] = [p.detach().clone().requires_grad_(True) for p in params]
    old[name] = torch.optim.Adam(refs[name], lr=3e-4, fused=True)
    for _ in range(3):  # the old run's steps
      for p in refs[name]:
        p.grad = torch.randn(p.shape, generator=g)
      old[name].step()
    state[name] = old[name].state_dict()
    state[name]["param_groups"][0]["capturable"] = True  # as a CUDA run saved it
    with torch.no_grad():
      for p, ref in zip(params, refs[name]):
        p.copy_(ref)  # the checkpoint's weights (the agent's own load_state_dict writes them this way)
  agent.load_optimizer_state(state)
  opts = {"actor": agent.actor_opt, "critic": agent.critic_opt, "disc": agent.disc_opt, "alpha": agent.alpha_opt}
  for name, opt in opts.items():
    params = opt.param_groups[0]["params"]
    assert float(opt.state[params[0]]["step"]) == 3.0
    for p, ref in zip(params, refs[name]):
      grad = torch.randn(p.shape, generator=g)
      p.grad, ref.grad = grad.clone(), grad.clone()
    opt.step()
    old[name].step()
    for p, ref in zip(params, refs[name]):
      assert torch.allclose(p, ref, atol=1e-7, rtol=0), name


@pytest.mark.parametrize(
  "layers", [2, 8, 9], ids=["grads-in-place", "gathered-at-17-parameters", "gathered-past-16-parameters"]
)
def test_flat_adam_kernel_reads_gradients_in_place_and_steps_a_missing_one_as_zero(layers):
  """The Warp step reads each parameter's gradient where autograd left it (up to 16 parameters;
  a deeper network's are concatenated first): torch Adam's steps either way. A parameter without
  a gradient is stepped with a zero one, which leaves it where it is while its moments are zero."""
  torch.manual_seed(0)
  net = torch.nn.Sequential(*[torch.nn.Linear(5, 5) for _ in range(layers)])
  idle = torch.nn.Parameter(torch.full((3,), 0.25))  # gets no gradient
  ref = copy.deepcopy(net)
  opt = FlatAdam([*net.parameters(), idle], lr=1e-2, warp_kernel=True)
  ref_opt = torch.optim.Adam(ref.parameters(), lr=1e-2)
  assert len(opt.flat.params) == 2 * layers + 1
  g = torch.Generator().manual_seed(1)
  for _ in range(4):
    x = torch.randn(16, 5, generator=g)
    for model, optimizer in ((net, opt), (ref, ref_opt)):
      optimizer.zero_grad()
      (model(x) ** 2).mean().backward()
      optimizer.step()
  assert _max_diff(net, ref) < 2e-6
  assert max((p - q).abs().max().item() for p, q in zip(net.parameters(), _fresh(layers).parameters())) > 0.02
  assert torch.equal(idle.detach(), torch.full((3,), 0.25))


def _fresh(layers):
  torch.manual_seed(0)
  return torch.nn.Sequential(*[torch.nn.Linear(5, 5) for _ in range(layers)])


@pytest.mark.parametrize("warp_kernel", [True, False], ids=["warp-kernels", "torch-ops"])
def test_flat_adam_moves_a_tracked_target_toward_the_stepped_weights(warp_kernel):
  net, target = _net(0), _net(5)
  opt = FlatAdam(net.parameters(), lr=1e-2, warp_kernel=warp_kernel)
  flat_target = FlatParameters(target.parameters())
  opt.track(flat_target, 0.1)
  before = [p.detach().clone() for p in target.parameters()]
  _train(net, opt, 1)
  for old, new, online in zip(before, target.parameters(), net.parameters()):
    assert torch.allclose(new, torch.lerp(old, online.detach(), 0.1), atol=1e-7, rtol=0)
  assert flat_target.buffer[1:64].abs().max() == 0  # padding after the 0-dim parameter stays zero
  with pytest.raises(ValueError, match="laid out like"):
    opt.track(FlatParameters(torch.nn.Linear(3, 3).parameters()), 0.1)
  with pytest.raises(ValueError, match="tau"):
    opt.track(FlatParameters(_net(1).parameters()), 0.0)


def test_flat_adam_begun_step_counts_once_and_a_forgotten_one_is_begun_again():
  """begin_step computes the step's bias corrections early (on another stream in the agent's
  update); called again before the step, it does not count the step twice."""
  ours, ref = _net(0), _net(0)
  opt = FlatAdam(ours.parameters(), lr=1e-2, warp_kernel=True)
  ref_opt = torch.optim.Adam(ref.parameters(), lr=1e-2)
  for _ in range(3):
    opt.begin_step()
    opt.begin_step()
    _train(ours, opt, 1)
    _train(ref, ref_opt, 1)
  assert float(opt.state[ours[0].weight]["step"]) == 3.0
  assert _max_diff(ours, ref) < 2e-6
  # a begun step forgotten (a failed capture ran none of it) is begun again by the next step
  opt.begin_step()
  opt._step.sub_(1.0)  # as if the capture had not run the count's kernel either
  opt.forget_begun_step()
  _train(ours, opt, 1)
  _train(ref, ref_opt, 1)
  assert float(opt.state[ours[0].weight]["step"]) == 4.0
  assert _max_diff(ours, ref) < 2e-6


def test_flat_parameters_refuse_no_parameters_and_mixed_dtypes():
  with pytest.raises(ValueError, match="at least one parameter"):
    FlatParameters([])
  with pytest.raises(ValueError, match="one dtype and device"):
    FlatParameters([torch.nn.Parameter(torch.zeros(3)), torch.nn.Parameter(torch.zeros(3, dtype=torch.float64))])


def test_flat_adam_refuses_two_groups_and_targets_shaped_otherwise():
  a, b = torch.nn.Parameter(torch.zeros(3)), torch.nn.Parameter(torch.zeros(2))
  with pytest.raises(ValueError, match="one parameter group"):
    FlatAdam([{"params": [a]}, {"params": [b], "lr": 0.1}])
  opt = FlatAdam([torch.nn.Parameter(torch.zeros(3, 3)), torch.nn.Parameter(torch.zeros(3))])
  other = FlatParameters([torch.nn.Parameter(torch.zeros(9)), torch.nn.Parameter(torch.zeros(3))])
  assert other.offsets == opt.flat.offsets and other.buffer.shape == opt.flat.buffer.shape  # only the shapes differ
  with pytest.raises(ValueError, match="laid out like"):
    opt.track(other, 0.5)


@pytest.mark.parametrize("warp_kernel", [True, False], ids=["warp-kernels", "torch-ops"])
def test_flat_adam_tracks_at_tau_1_as_a_copy_and_refuses_tau_above_1(warp_kernel):
  net, target = _net(0), _net(5)
  opt = FlatAdam(net.parameters(), lr=1e-2, warp_kernel=warp_kernel)
  flat_target = FlatParameters(target.parameters())
  with pytest.raises(ValueError, match=r"tau=1.5 must be in \(0, 1\]"):
    opt.track(flat_target, 1.5)
  opt.track(flat_target, 1.0)  # a hard copy after each step
  _train(net, opt, 2)
  assert _max_diff(net, _net(0)) > 1e-3
  assert _max_diff(target, net) < 1e-6  # the kernel: target + 1 * (p - target), to rounding


def test_flat_adam_refuses_a_weight_decay_state():
  net = _net(0)
  ref_opt = torch.optim.Adam(net.parameters(), lr=1e-2, weight_decay=0.01)
  _train(net, ref_opt, 1)
  opt = FlatAdam(_net(0).parameters(), lr=1e-2)
  with pytest.raises(ValueError, match="weight_decay=0.01 is not supported"):
    opt.load_state_dict(ref_opt.state_dict())


def test_flat_adam_loading_a_state_without_a_parameters_moments_zeroes_them():
  """torch's Adam keeps no state for a parameter it never stepped (it had no gradient): loaded,
  that parameter's moments are zero again, not what FlatAdam had before, and its steps go on as torch's."""
  torch.manual_seed(0)
  net, idle = torch.nn.Linear(4, 3), torch.nn.Parameter(torch.full((2,), 0.5))
  opt = FlatAdam([*net.parameters(), idle], lr=1e-2)
  for _ in range(3):  # every moment nonzero, idle's included
    opt.zero_grad()
    (net(torch.ones(1, 4)).sum() + idle.sum()).backward()
    opt.step()
  assert opt.state[idle]["exp_avg"].abs().min() > 0.1
  ref_opt = torch.optim.Adam([*net.parameters(), idle], lr=1e-2)
  for _ in range(2):
    ref_opt.zero_grad()
    net(torch.ones(1, 4)).sum().backward()  # idle gets no gradient: torch's Adam keeps no state for it
    ref_opt.step()
  assert idle not in ref_opt.state
  opt.load_state_dict(ref_opt.state_dict())
  assert float(opt.state[net.weight]["step"]) == 2.0
  for key in ("exp_avg", "exp_avg_sq"):
    assert torch.equal(opt.state[idle][key], torch.zeros(2)), key
  assert torch.equal(opt.state[net.bias]["exp_avg"], ref_opt.state[net.bias]["exp_avg"])


def test_flat_adam_refuses_a_state_at_two_step_counts_and_restarts_an_unstepped_one():
  a, b = torch.nn.Parameter(torch.ones(3)), torch.nn.Parameter(torch.ones(2))
  ref_opt = torch.optim.Adam([a, b], lr=1e-2)
  fresh = ref_opt.state_dict()  # no step taken yet: no state
  a.grad = torch.ones(3)
  ref_opt.step()  # b had no gradient: a at step 1, then both
  b.grad = torch.ones(2)
  ref_opt.step()
  opt = FlatAdam([torch.nn.Parameter(torch.ones(3)), torch.nn.Parameter(torch.ones(2))], lr=1e-2, warp_kernel=True)
  with pytest.raises(ValueError, match=r"different step counts \[1.0, 2.0\]"):
    opt.load_state_dict(ref_opt.state_dict())
  x, y = opt.param_groups[0]["params"]
  for _ in range(2):
    x.grad, y.grad = torch.ones(3), torch.ones(2)
    opt.step()
  opt.load_state_dict(fresh)
  assert float(opt.state[x]["step"]) == 0.0
  x.grad, y.grad = torch.full((3,), 0.3), torch.full((2,), 0.3)
  before = x.detach().clone()
  opt.step()  # Adam's first step again: lr * sign(grad), bias corrected
  assert torch.allclose(before - x.detach(), torch.full((3,), 1e-2), atol=1e-7, rtol=0)


@pytest.mark.parametrize("warp_kernel", [True, False], ids=["warp-kernels", "torch-ops"])
def test_flat_adam_refuses_a_tracked_target_whose_parameter_left_its_buffer(warp_kernel):
  net, target = _net(0), _net(5)
  opt = FlatAdam(net.parameters(), lr=1e-2, warp_kernel=warp_kernel)
  opt.track(FlatParameters(target.parameters()), 0.1)
  target[0].bias.data = target[0].bias.data.clone()  # would no longer follow
  with pytest.raises(RuntimeError, match="no longer live in their flat buffer"):
    _train(net, opt, 1)


@pytest.mark.parametrize("warp_kernel", [True, False], ids=["warp-kernels", "torch-ops"])
def test_flat_adam_state_after_a_load_is_the_stepped_state(warp_kernel):
  """After load_state_dict the optimizer's state is its flat buffers again: the next steps count
  there and the next state_dict (a resumed run's checkpoint) saves them, not the loaded copies."""
  ours, ref = _net(0), _net(0)
  ref_opt = torch.optim.Adam(ref.parameters(), lr=1e-2)
  _train(ref, ref_opt, 2)
  ours.load_state_dict(ref.state_dict())
  opt = FlatAdam(ours.parameters(), lr=1e-2, warp_kernel=warp_kernel)
  opt.load_state_dict(ref_opt.state_dict())
  _train(ours, opt, 3, seed=2)
  _train(ref, ref_opt, 3, seed=2)
  saved = opt.state_dict()["state"]
  assert float(opt.state[ours[0].weight]["step"]) == 5.0 and float(saved[1]["step"]) == 5.0
  assert torch.allclose(saved[1]["exp_avg"], ref_opt.state[ref[0].weight]["exp_avg"], rtol=1e-5, atol=1e-9)
  assert opt.state[ours[0].weight]["exp_avg"].data_ptr() == opt._exp_avg.data_ptr() + 4 * opt.flat.offsets[1]


@pytest.mark.parametrize("warp_kernel", [True, False], ids=["warp-kernels", "torch-ops"])
def test_flat_adam_steps_at_the_groups_current_learning_rate(warp_kernel):
  """A learning rate set on the param group after construction (a schedule, a loaded state) is the
  one the next steps take, as in torch's Adam; the CPU's default is the torch ops."""
  assert FlatAdam(_net(0).parameters()).warp_kernel is False
  ours, ref = _net(0), _net(0)
  opt = FlatAdam(ours.parameters(), lr=1e-2, warp_kernel=warp_kernel)
  ref_opt = torch.optim.Adam(ref.parameters(), lr=1e-2)
  _train(ours, opt, 2)
  _train(ref, ref_opt, 2)
  opt.param_groups[0]["lr"] = ref_opt.param_groups[0]["lr"] = 5e-2
  _train(ours, opt, 2, seed=3)
  _train(ref, ref_opt, 2, seed=3)
  assert _max_diff(ours, ref) < 2e-6
  opt.param_groups[0]["lr"] = 0.0
  before = [p.detach().clone() for p in ours.parameters()]
  _train(ours, opt, 1)
  assert all(torch.equal(p, b) for p, b in zip(ours.parameters(), before))


def test_flat_adam_left_as_it_was_by_a_refused_state_and_a_load_drops_a_begun_step():
  """A refused state was refused after it had replaced the settings (a weight-decay state left
  weight_decay=0.01 behind) or the moments (two step counts); and a step begun before a load took
  the old count's bias corrections and did not count itself."""
  ours, ref = _net(0), _net(0)
  opt = FlatAdam(ours.parameters(), lr=1e-2, warp_kernel=True)
  _train(ours, opt, 2)
  kept = copy.deepcopy(opt.state_dict())
  decayed = torch.optim.Adam(_net(0).parameters(), lr=5e-3, weight_decay=0.01)
  uneven = copy.deepcopy(kept)
  first = next(iter(uneven["state"]))
  uneven["state"][first]["step"] = torch.tensor(7.0)
  for refused, message in (
    (decayed.state_dict(), "weight_decay=0.01 is not supported"),
    (uneven, r"step counts \[2.0, 7.0\]"),
  ):
    with pytest.raises(ValueError, match=message):
      opt.load_state_dict(refused)
    now = opt.state_dict()
    assert now["param_groups"] == kept["param_groups"]
    assert all(
      torch.equal(now["state"][i][key], kept["state"][i][key]) for i in kept["state"] for key in kept["state"][i]
    )
  # A step begun, then a load, then the step: as the load and the step alone.
  ref_opt = FlatAdam(ref.parameters(), lr=1e-2, warp_kernel=True)
  _train(ref, ref_opt, 2)
  opt.begin_step()
  for o in (opt, ref_opt):
    o.load_state_dict(kept)
  _train(ours, opt, 1, seed=3)
  _train(ref, ref_opt, 1, seed=3)
  assert float(opt.state[ours[0].weight]["step"]) == float(ref_opt.state[ref[0].weight]["step"]) == 3.0
  assert _max_diff(ours, ref) == 0.0


@pytest.mark.parametrize("warp_kernel", [True, False], ids=["warp-kernels", "torch-ops"])
def test_flat_adam_steps_with_the_flat_gradient_its_hook_rewrote(warp_kernel):
  """grad_hook (distributed training's averaging) sees every gradient in the buffer's layout, the
  padding zero, and the step takes what it leaves: here one weight's gradient negated and the
  scale's zeroed, as a reference that edits its .grad before the step."""
  hooked, ref = _net(0), _net(0)
  opt = FlatAdam(hooked.parameters(), lr=1e-2, warp_kernel=warp_kernel)
  seen = []

  def edit(grad):
    seen.append(grad.clone())
    scale, weight, _, _, _ = opt.flat.views(grad)  # in the order of parameters()
    weight.neg_()
    scale.zero_()

  opt.grad_hook = edit
  ref_opt = FlatAdam(ref.parameters(), lr=1e-2, warp_kernel=warp_kernel)
  g = torch.Generator().manual_seed(1)
  for _ in range(3):
    x = torch.randn(64, 7, generator=g)
    for net, o in ((hooked, opt), (ref, ref_opt)):
      o.zero_grad()
      _loss(net, x).backward()
      if net is ref:
        ref[0].weight.grad.neg_()
        ref.scale.grad.zero_()
      o.step()
  assert len(seen) == 3 and seen[0].shape == opt.flat.buffer.shape
  assert all(view.abs().sum() > 0 for view in opt.flat.views(seen[0]))  # every parameter's gradient, in place
  padding = torch.ones_like(seen[0], dtype=torch.bool)
  for view in opt.flat.views(padding):
    view.fill_(False)
  assert padding.any() and not seen[0][padding].any()
  assert _max_diff(hooked, ref) < 1e-6 and hooked.scale == torch.tensor(0.7)  # a zero gradient leaves it
