"""Networks: the twin critics' layouts, aligned layers and the actor's draws, on the CPU."""

import math

import pytest
import torch

from diayn_warp.diayn.networks import Actor, AlignedLinear, TwinQ, mlp, trunk, upgrade_twin_q_adam_state


def test_critics_saved_unstacked_load_into_the_stacked_twin_q():
  """Checkpoints and schema-1 bundles hold the twin critics as two MLPs (q1, q2); they load into the
  stacked TwinQ with the same Q values, and their Adam moments continue the same optimisation."""
  torch.manual_seed(0)
  x, a = torch.randn(32, 5), torch.randn(32, 2)
  legacy = torch.nn.ModuleDict({"q1": mlp(7, (16, 16), 1), "q2": mlp(7, (16, 16), 1)})
  legacy_opt = torch.optim.Adam(legacy.parameters(), lr=1e-2)

  def legacy_loss():
    xa = torch.cat([x, a], -1)
    return (legacy["q1"](xa) ** 2).mean() + (legacy["q2"](xa) ** 2).mean()

  for _ in range(3):
    legacy_opt.zero_grad()
    legacy_loss().backward()
    legacy_opt.step()
  stacked = TwinQ(5, 2, (16, 16))
  stacked.load_state_dict(legacy.state_dict())
  opt = torch.optim.Adam(stacked.parameters(), lr=1e-2)
  opt.load_state_dict(upgrade_twin_q_adam_state(legacy_opt.state_dict()))
  q1, q2 = stacked(x, a)
  xa = torch.cat([x, a], -1)
  assert torch.allclose(q1, legacy["q1"](xa).squeeze(-1), atol=1e-6)
  assert torch.allclose(q2, legacy["q2"](xa).squeeze(-1), atol=1e-6)
  # one more step on each side from the converted moments: the same weights again
  legacy_opt.zero_grad()
  legacy_loss().backward()
  legacy_opt.step()
  opt.zero_grad()
  q1, q2 = stacked(x, a)
  ((q1**2).mean() + (q2**2).mean()).backward()
  opt.step()
  assert torch.allclose(stacked.weight_1[1], legacy["q2"][2].weight.T, atol=1e-6)
  assert torch.allclose(stacked.bias_2[0, 0], legacy["q1"][4].bias, atol=1e-6)


def test_acting_draws_the_action_that_sample_draws():
  """Collection acts through sample_action (no log-probability): the same action from the same RNG
  state, and the RNG left where sample leaves it (later draws of a run stay the same)."""
  actor = Actor(7, 3, (32, 32), [-2.0, -1.0, 0.0], [2.0, 1.0, 0.5])
  x = torch.randn(256, 7, generator=torch.Generator().manual_seed(1))
  torch.manual_seed(5)
  sampled, _ = actor.sample(x)
  after_sample = torch.get_rng_state()
  torch.manual_seed(5)
  acted = actor.sample_action(x)
  assert torch.equal(acted, sampled)
  assert torch.equal(torch.get_rng_state(), after_sample)
  # Noise was drawn: the sample is not the deterministic action (log-std starts near -1.5, std 0.2).
  assert (acted - actor.deterministic(x)).abs().mean().item() > 0.05
  assert bool((acted >= torch.tensor([-2.0, -1.0, 0.0])).all() and (acted <= torch.tensor([2.0, 1.0, 0.5])).all())


def test_aligned_layers_compute_the_unpadded_products():
  """On CUDA the first layers pad a 67-wide (actor) or 73-wide (critic) input to a multiple of 8
  with zero features and zero weights, and compiled, the narrow output layers pad their outputs
  (the discriminator's 50 logits, the policy's two 6-wide heads as one product). Forced on here:
  outputs and gradients stay the unpadded ones, and the parameters keep their shapes."""
  torch.manual_seed(0)
  layer, critic, logits = trunk(67, (64,))[0], TwinQ(67, 6, (64, 64)), mlp(64, (32,), 50)[-1]
  actor = Actor(67, 6, (64,), [-1.0] * 6, [1.0] * 6)
  assert isinstance(layer, AlignedLinear) and isinstance(logits, AlignedLinear)
  x, a, h = torch.randn(32, 67, requires_grad=True), torch.randn(32, 6), torch.randn(32, 32)
  results = []
  for align in (False, True):
    layer.align = critic.align = logits.align = actor.align = align
    q1, q2 = critic(x, a)
    y, z = layer(x), logits(h)
    mean, log_std = actor.distribution_params(x)
    total = y.square().sum() + q1.sum() + 2 * q2.sum() + (z * z.detach()).sum() + (mean * log_std).sum()
    grads = torch.autograd.grad(
      total, [x, layer.weight, critic.weight_0, logits.weight, actor.log_std.weight, actor.mean.bias]
    )
    results.append((y, q1, q2, z, mean, log_std, *grads))
  for plain, padded in zip(*results):
    assert plain.shape == padded.shape
    assert torch.allclose(plain, padded, atol=1e-5, rtol=1e-5)
  assert critic.weight_0.shape == (2, 73, 64) and logits.weight.shape == (50, 32)  # checkpoints, bundles unchanged


def test_compiled_twin_q_computes_its_output_layer_as_a_dot_product():
  """Compiled, each critic's 1-wide output layer is a per-row dot product (it fuses into the last
  ReLU), not a matrix product: the same Q values and gradients."""

  torch.manual_seed(0)
  critic = TwinQ(9, 3, (16, 16))
  x, a = torch.randn(32, 9), torch.randn(32, 3, requires_grad=True)
  traced_graphs = []

  def recording_backend(gm, example_inputs):
    traced_graphs.append(gm)
    return gm.forward

  def values_and_grads(fn):
    q1, q2 = fn(x, a)
    return (
      q1,
      q2,
      *torch.autograd.grad(q1.square().sum() + q2.sum(), [a, critic.weight_2, critic.bias_2, critic.weight_0]),
    )

  compiled = torch.compile(critic.forward, backend=recording_backend, fullgraph=True)
  for eager, traced in zip(values_and_grads(critic), values_and_grads(compiled)):
    assert torch.allclose(eager, traced, atol=1e-5, rtol=1e-5)
  products = [node for node in traced_graphs[0].graph.nodes if node.target is torch.bmm]
  assert len(products) == critic.num_layers - 1  # the two hidden layers; the output layer is no product


def test_twin_q_keeps_its_activations_in_the_autocast_dtype(monkeypatch):
  """Under bf16 autocast (--bf16, CUDA only) each layer's float32 bias was cast to the layer's
  float32 input, not to its bf16 product: the sum was promoted to float32, so the critics' hidden
  activations (and their saved copies) were float32 and each next product cast them back. CPU
  autocast runs the same ops as CUDA's; the activations must match nn.Linear's, the actor's."""
  seen = []
  relu = torch.relu
  monkeypatch.setattr(torch, "relu", lambda x: seen.append(x.dtype) or relu(x))
  critic, linear = TwinQ(5, 2, (16, 16)), torch.nn.Linear(7, 16)
  x, a = torch.randn(4, 5), torch.randn(4, 2)
  with torch.autocast("cpu", dtype=torch.bfloat16):
    q1, q2 = critic(x, a)
    reference = linear(torch.cat([x, a], -1)).dtype
  assert reference == torch.bfloat16 and seen == [reference, reference]
  assert q1.dtype == q2.dtype == torch.float32  # the Q values are float32 for the losses
  seen.clear()
  critic(x, a)  # without autocast: float32 throughout
  assert seen == [torch.float32, torch.float32]


def test_alignment_pads_to_multiples_of_8_on_cuda_only_and_outputs_only_when_compiled(monkeypatch):
  """The padded widths themselves (the products are the same either way): a 67-wide input gets 5
  zero features, a 73-wide 7, a 64-wide none; eagerly on CUDA only the inputs, compiled on CUDA
  the narrow outputs as well, and on the CPU nothing unless forced."""
  from types import SimpleNamespace

  from diayn_warp.diayn.networks import _align_outputs, _align_pad

  cuda, cpu = SimpleNamespace(is_cuda=True), torch.zeros(1)
  assert [_align_pad(width, cuda, None) for width in (67, 73, 64, 1)] == [5, 7, 0, 7]
  assert _align_pad(67, cpu, None) == 0 and _align_pad(67, cpu, True) == 5 and _align_pad(67, cuda, False) == 0
  assert _align_outputs(cuda, None) is False  # eagerly
  assert _align_outputs(cpu, True) is True and _align_outputs(cuda, False) is False
  compiled = torch.compile(lambda x: x + 1 if _align_outputs(x, None) else x - 1, backend="eager", fullgraph=True)
  assert compiled(torch.zeros(2)).tolist() == [-1.0, -1.0]  # compiled, but on the CPU: no output padding
  shapes = []
  linear = torch.nn.functional.linear

  def recording_linear(x, weight, bias=None):
    shapes.append((tuple(x.shape), tuple(weight.shape)))
    return linear(x, weight, bias)

  first, logits = AlignedLinear(67, 64), AlignedLinear(32, 50)
  first.align = logits.align = True
  monkeypatch.setattr(torch.nn.functional, "linear", recording_linear)
  first(torch.randn(4, 67))
  logits(torch.randn(4, 32))
  assert shapes == [((4, 72), (64, 72)), ((4, 32), (56, 32))]  # 67 inputs padded to 72, 50 outputs to 56


def test_actors_deterministic_action_is_the_squashed_mean():
  actor = Actor(3, 2, (8,), [-2.0, 0.0], [2.0, 1.0])
  with torch.no_grad():
    actor.mean.weight.zero_()
    actor.mean.bias.copy_(torch.tensor([3.0, -0.5]))
  action = actor.deterministic(torch.randn(5, 3))
  expected = torch.tensor([2.0 * math.tanh(3.0), 0.5 + 0.5 * math.tanh(-0.5)])  # scale * tanh(mean) + bias
  assert torch.allclose(action, expected.expand(5, 2), atol=1e-6)
  assert torch.equal(actor(torch.randn(5, 3)), action)


def test_twin_q_layers_and_the_actors_heads_are_initialised_like_nn_linear():
  """Each critic's slice of layer i uniform in +-1/sqrt(fan_in), as nn.Linear's default, and so
  are the actor's two heads (not zero: the initial policy's mean varies with the state)."""
  torch.manual_seed(0)
  actor = Actor(7, 6, (64,), [-1.0] * 6, [1.0] * 6)
  for head in (actor.mean, actor.log_std):
    assert 0.9 / 8 < head.weight.abs().max() <= 1 / 8
  critic = TwinQ(20, 5, (64, 32))
  for i, fan_in in enumerate((25, 64, 32)):
    bound = 1 / math.sqrt(fan_in)
    weight, bias = getattr(critic, f"weight_{i}"), getattr(critic, f"bias_{i}")
    assert bias.abs().max() <= bound and weight.abs().max() <= bound and weight.abs().max() > 0.9 * bound
    assert abs(weight.std().item() - bound / math.sqrt(3)) < 0.1 * bound  # uniform(-b, b): std b / sqrt(3)


def test_critic_adam_states_of_other_layouts_are_refused_and_an_unstepped_one_converts():
  legacy = torch.nn.ModuleDict({"q1": mlp(7, (16, 16), 1), "q2": mlp(7, (16, 16), 1)})
  fresh = upgrade_twin_q_adam_state(torch.optim.Adam(legacy.parameters(), lr=1e-2).state_dict())
  assert fresh["state"] == {} and fresh["param_groups"][0]["params"] == [0, 1, 2, 3, 4, 5]
  stacked = TwinQ(5, 2, (16, 16))
  opt = torch.optim.Adam(stacked.parameters(), lr=1e-2)
  opt.load_state_dict(fresh)
  assert opt.param_groups[0]["lr"] == 1e-2 and not opt.state
  with pytest.raises(ValueError, match="neither the stacked nor the per-critic layout"):
    upgrade_twin_q_adam_state(torch.optim.Adam(mlp(7, (16, 16), 1).parameters()).state_dict())  # one critic: 6


def test_critics_saved_unstacked_load_into_a_twin_q_inside_a_larger_module():
  """A checkpoint's agent state names the critics under a prefix (critic.q1.0.weight, ...): loading
  the parent rewrites the prefixed keys into the stacked layout too."""
  torch.manual_seed(0)
  x, a = torch.randn(8, 5), torch.randn(8, 2)
  legacy = torch.nn.ModuleDict({"critic": torch.nn.ModuleDict({"q1": mlp(7, (16, 16), 1), "q2": mlp(7, (16, 16), 1)})})
  parent = torch.nn.ModuleDict({"critic": TwinQ(5, 2, (16, 16))})
  parent.load_state_dict(legacy.state_dict())
  q1, q2 = parent["critic"](x, a)
  xa = torch.cat([x, a], -1)
  assert torch.allclose(q1, legacy["critic"]["q1"](xa).squeeze(-1), atol=1e-6)
  assert torch.allclose(q2, legacy["critic"]["q2"](xa).squeeze(-1), atol=1e-6)


def test_merged_heads_compute_the_two_heads_products_and_merge_only_where_that_aligns_rows(monkeypatch):
  """Acting on CUDA runs the heads as one product when two side by side have 16-byte rows and one
  alone has not (6-wide float32: yes; 8-wide: already aligned; 17-wide: still not; 6-wide bf16: 12
  values, not 8's multiple). The merged product gives the separate heads' values."""
  from diayn_warp.diayn import networks

  assert [networks.merging_aligns(w, 4) for w in (6, 8, 17, 2)] == [True, False, False, True]
  assert [networks.merging_aligns(w, 2) for w in (6, 4, 8)] == [False, True, False]
  assert networks._merge_heads(torch.zeros(3, 8), 6) is False  # the CPU keeps the separate heads
  actor = Actor(7, 6, (32,), [-1.0] * 6, [1.0] * 6)
  x = torch.randn(64, 7, generator=torch.Generator().manual_seed(3))
  with torch.no_grad():
    separate = actor.distribution_params(x)
    monkeypatch.setattr(networks, "_merge_heads", lambda h, width: True)
    weights = []
    linear = torch.nn.functional.linear
    monkeypatch.setattr(
      torch.nn.functional, "linear", lambda x, w, b=None: weights.append(tuple(w.shape)) or linear(x, w, b)
    )
    merged = actor.distribution_params(x)
  assert weights == [(32, 7), (12, 32)]  # the trunk's layer, then both heads in one product
  assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(separate, merged))
  assert merged[0].shape == merged[1].shape == (64, 6)


def test_a_trunk_acting_on_cuda_fuses_each_relu_into_its_product_with_the_same_values(monkeypatch):
  """On CUDA without autograd each Linear + ReLU is one product with a bias-ReLU epilogue
  (torch._addmm_activation, on the CPU its addmm and ReLU). Forced on here: the same activations
  as the layers one by one, the first layer's padding kept, and a slice starting at a ReLU (the
  bundle's trunk after its first layer) still applies that ReLU."""
  from diayn_warp.diayn import networks

  assert networks._fuses_relu(torch.zeros(3, 8)) is False  # the CPU runs the layers one by one
  net = trunk(67, (32, 16))
  net[0].align = True  # as on CUDA: 67 features padded to 72
  x = torch.randn(40, 67, generator=torch.Generator().manual_seed(4))
  with torch.no_grad():
    layers = net[1](net[0](x))
    layers = net[3](net[2](layers))
    sliced_ref = net[1:](torch.randn(40, 32, generator=torch.Generator().manual_seed(5)) - 0.5)
    monkeypatch.setattr(networks, "_fuses_relu", lambda x: True)
    calls = []
    fused_op = torch._addmm_activation
    monkeypatch.setattr(
      torch, "_addmm_activation", lambda b, m1, m2: calls.append(tuple(m1.shape)) or fused_op(b, m1, m2)
    )
    fused = net(x)
    sliced = net[1:](torch.randn(40, 32, generator=torch.Generator().manual_seed(5)) - 0.5)
  assert calls == [(40, 72), (40, 32), (40, 32)]  # padded first layer, second layer; the slice's second layer
  assert torch.allclose(fused, layers, atol=1e-6) and (fused == 0).any() and (fused > 0).any()
  assert torch.allclose(sliced, sliced_ref, atol=1e-6) and (sliced_ref == 0).any()
  assert isinstance(net[1:], networks.Trunk) and list(net.state_dict()) == ["0.weight", "0.bias", "2.weight", "2.bias"]


def test_a_normalized_discriminator_standardizes_its_input_with_running_statistics():
  """disc.normalize: observe() moves the running mean and variance 1% of the way to each batch's
  masked statistics; logits are those of the standardized features, so features 100x smaller
  with a shifted mean give the same logits once the statistics have followed them."""
  from diayn_warp.diayn.networks import Discriminator

  torch.manual_seed(0)
  disc = Discriminator(2, 5, (16,), normalize=True)
  g = torch.Generator().manual_seed(1)
  x = torch.randn(512, 2, generator=g) * torch.tensor([0.01, 0.03]) + torch.tensor([2.0, -1.0])
  weights = torch.full((512,), 1 / 500)
  weights[500:] = 0.0  # masked rows count in no statistic
  x[500:] = 1e6
  disc.observe(x, weights)
  assert torch.allclose(disc.feature_mean, 0.01 * x[:500].mean(0), rtol=1e-5)
  for _ in range(2000):
    disc.observe(x, weights)
  assert torch.allclose(disc.feature_mean, x[:500].mean(0), rtol=1e-4)
  assert torch.allclose(disc.feature_var, x[:500].var(0, unbiased=False), rtol=1e-3)
  plain = Discriminator(2, 5, (16,))
  plain.net.load_state_dict(disc.net.state_dict())
  standardized = (x[:500] - x[:500].mean(0)) / x[:500].std(0, unbiased=False)
  assert torch.allclose(disc(x[:500]), plain(standardized), atol=1e-3)
  assert set(Discriminator(2, 5, (16,)).state_dict()) == set(plain.state_dict())  # off: no buffers, old bundles load


def test_a_normalized_discriminators_stats_hook_gives_the_statistics_of_batches_together():
  """Distributed training averages observe()'s moments over the processes (stats_hook): two
  discriminators that each see half a batch then move as one that sees all of it, for features
  of a small spread far from zero too."""
  import copy

  from diayn_warp.diayn.networks import Discriminator

  g = torch.Generator().manual_seed(2)
  x = torch.randn(256, 3, generator=g) * torch.tensor([0.01, 1.0, 0.2]) + torch.tensor([3.0, -1.0, 0.0])
  x[128:] += torch.tensor([0.02, 0.5, 0.0])  # the halves differ: their own statistics are not the whole's
  halves_rows, half_weights = (x[:128], x[128:]), torch.full((128,), 1 / 128)
  whole = Discriminator(3, 4, (8,), normalize=True)
  halves = [Discriminator(3, 4, (8,), normalize=True) for _ in range(2)]

  def moments_of(disc, rows):  # what this half hands its hook, from a copy
    seen = []
    probe = copy.deepcopy(disc)
    probe.stats_hook = seen.append
    probe.observe(rows, half_weights)
    return seen[0]

  for _ in range(300):
    whole.observe(x, torch.full((256,), 1 / 256))
    mean_moments = sum(moments_of(half, rows) for half, rows in zip(halves, halves_rows)) / 2
    for half, rows in zip(halves, halves_rows):
      half.stats_hook = lambda moments, mean=mean_moments: moments.copy_(mean)  # the all-reduce's average
      half.observe(rows, half_weights)
  for half in halves:
    assert torch.allclose(half.feature_mean, whole.feature_mean, rtol=1e-6)
    assert torch.allclose(half.feature_var, whole.feature_var, rtol=1e-5)
  alone = Discriminator(3, 4, (8,), normalize=True)
  for _ in range(300):
    alone.observe(x[:128], half_weights)
  assert not torch.allclose(alone.feature_var, whole.feature_var, rtol=0.1)  # one half's own statistics are not


def test_layer_norm_critics_standardize_each_hidden_layer_and_keep_the_parameters():
  torch.manual_seed(0)
  plain, normed = TwinQ(5, 2, (16, 8)), TwinQ(5, 2, (16, 8), layer_norm=True)
  normed.load_state_dict(plain.state_dict())  # the same parameters: no gain or shift of its own
  assert list(normed.state_dict()) == list(plain.state_dict())
  x, a = torch.randn(64, 5), torch.rand(64, 2) * 2 - 1
  # Reference in float64: each critic's hidden pre-activations standardized over the width
  # (biased variance, eps 1e-5 as torch's layer_norm), then ReLU.
  for critic, q in enumerate(normed(x, a)):
    h = torch.cat([x, a], dim=-1).double()
    for i in range(normed.num_layers - 1):
      h = h @ getattr(normed, f"weight_{i}")[critic].double() + getattr(normed, f"bias_{i}")[critic].double()
      h = torch.relu((h - h.mean(-1, keepdim=True)) / torch.sqrt(h.var(-1, unbiased=False, keepdim=True) + 1e-5))
    last = normed.num_layers - 1
    want = h @ getattr(normed, f"weight_{last}")[critic].double() + getattr(normed, f"bias_{last}")[critic].double()
    torch.testing.assert_close(q.double(), want.squeeze(-1), rtol=1e-5, atol=1e-5)
  # Off, the same weights give other values: the option changes the function, not the layout.
  assert not torch.allclose(plain(x, a)[0], normed(x, a)[0])
