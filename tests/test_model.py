"""FC-DenseNet: parity with the original implementation, shapes, errors, describe()."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY, nchw_to_nhwc

import ddl_jax
from ddl_jax.model import FCDenseNet, preprocess


@pytest.fixture(scope="module")
def original(parity_dir):
  model, variables = ddl_jax.load_torch_checkpoint(parity_dir / "fcdensenet_checkpoint.pt")
  io = np.load(parity_dir / "fcdensenet_io.npz")
  return model, variables, io


def test_param_count_default_config():
  model = FCDenseNet()
  shapes = ddl_jax.model.variable_shapes(model)
  n = ddl_jax.count_params(shapes)
  print(f"default FCDenseNet parameters: {n:,}")
  assert n == 531_438  # the paper's "0.53 million", and the original state dict's count


def test_preprocess_matches_reference(original):
  _, _, io = original
  x = preprocess(io["input_uint8_nhwc"])
  assert x.dtype == np.float32
  np.testing.assert_array_equal(x, nchw_to_nhwc(io["input"]))
  np.testing.assert_array_equal(np.asarray(preprocess(jnp.asarray(io["input_uint8_nhwc"]))), x)
  with pytest.raises(ValueError, match="uint8"):
    preprocess(np.zeros((2, 2, 3), np.float32))


def test_eval_forward_parity(original):
  model, variables, io = original
  out = jax.jit(lambda v, x: model.apply(v, x, train=False))(
    variables, preprocess(io["input_uint8_nhwc"])
  )
  ref = nchw_to_nhwc(io["output_eval"])
  assert out.shape == (2, 32, 64, 256)
  np.testing.assert_allclose(np.asarray(out), ref, atol=1e-5, rtol=0)
  np.testing.assert_allclose(np.linalg.norm(np.asarray(out), axis=-1), 1.0, atol=1e-5)


def test_train_forward_and_bn_update_parity(original, parity_dir):
  model, variables, io = original
  fn = jax.jit(lambda v, x: model.apply(v, x, train=True, mutable=["batch_stats"]))
  out, updated = fn(variables, preprocess(io["input_uint8_nhwc"]))
  np.testing.assert_allclose(np.asarray(out), nchw_to_nhwc(io["output_train"]), atol=1e-5, rtol=0)
  after = np.load(parity_dir / "fcdensenet_bn_after_train.npz")
  from ddl_jax.torch_checkpoint import _torch_name_map

  checked = 0
  for fpath, tkey in _torch_name_map(model.config()).items():
    if fpath[0] != "batch_stats":
      continue
    node = updated["batch_stats"]
    for p in fpath[1:]:
      node = node[p]
    np.testing.assert_allclose(
      np.asarray(node), after["module." + tkey], atol=1e-5, rtol=1e-5, err_msg=tkey
    )
    checked += 1
  assert checked == 78  # 39 BatchNorms x (running_mean, running_var)
  # eval and train differ a lot, so a mix-up could not pass the two checks above
  assert np.abs(io["output_train"] - io["output_eval"]).max() > 0.1


@pytest.mark.parametrize("hw", [(42, 64), (32, 50), (33, 33)])
def test_size_not_divisible_by_stride_is_a_clear_error(hw, tiny_model):
  model, variables = tiny_model  # stride 4
  with pytest.raises(ValueError, match="divisible by its stride 4") as e:
    model.apply(variables, jnp.zeros((1, *hw, 3)))
  bad = [v for v in hw if v % 4]
  assert f"{bad[0]} (nearest valid: {max(4, round(bad[0] / 4) * 4)})" in str(e.value)


def test_default_model_names_stride_32():
  with pytest.raises(ValueError, match=r"stride 32.*height 100 \(nearest valid: 96\)"):
    ddl_jax.model.check_network_input((1, 100, 320, 3), 32, 3)


def test_wrong_channel_count(tiny_model):
  model, variables = tiny_model
  with pytest.raises(ValueError, match="3 input channels"):
    model.apply(variables, jnp.zeros((1, 8, 8, 1)))
  with pytest.raises(ValueError, match=r"\(B, H, W, 3\)"):
    ddl_jax.describe(model, variables, np.zeros((1, 8, 8, 4), np.uint8))


def test_describe_any_size_equals_crop_of_padded_run(tiny_model):
  model, variables = tiny_model
  rng = np.random.default_rng(0)
  img = rng.integers(0, 256, size=(3, 13, 22, 3), dtype=np.uint8)
  desc = ddl_jax.describe(model, variables, img, batch_size=2)
  assert desc.shape == (3, 13, 22, 16)
  padded = np.pad(img, ((0, 0), (0, 3), (0, 2), (0, 0)), mode="reflect")
  full = jax.jit(model.apply)(variables, preprocess(padded))
  np.testing.assert_allclose(np.asarray(desc), np.asarray(full)[:, :13, :22], atol=1e-6)
  single = ddl_jax.describe(model, variables, img[1])
  np.testing.assert_allclose(np.asarray(single), np.asarray(desc[1]), atol=1e-6)


def test_describe_shift_average_is_the_mean_of_the_realigned_shifted_runs(tiny_model):
  """Independent float64 reference: describe each 1-px shifted copy, index back, average, normalise."""
  model, variables = tiny_model
  rng = np.random.default_rng(3)
  img = rng.integers(0, 256, size=(2, 13, 18, 3), dtype=np.uint8)
  got = np.asarray(ddl_jax.describe(model, variables, img, batch_size=2, shift_average=True))
  assert got.shape == (2, 13, 18, 16)
  h, w = img.shape[1:3]
  big = np.pad(img, ((0, 0), (0, 1), (0, 1), (0, 0)), mode="edge")
  ys, xs = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
  total = np.zeros(got.shape, np.float64)
  for dx, dy in ddl_jax.model.SHIFTS:
    d = np.asarray(ddl_jax.describe(model, variables, big[:, dy : dy + h, dx : dx + w]), np.float64)
    # d[:, y, x] describes input pixel (x + dx, y + dy); pixels left of / above the shift repeat the edge
    total += d[:, np.maximum(ys - dy, 0), np.maximum(xs - dx, 0)]
  ref = total / np.linalg.norm(total, axis=-1, keepdims=True)
  np.testing.assert_allclose(got, ref, atol=2e-6)
  np.testing.assert_allclose(np.linalg.norm(got, axis=-1), 1.0, atol=1e-5)
  plain = np.asarray(ddl_jax.describe(model, variables, img, batch_size=2))
  assert np.abs(got - plain).max() > 1e-2  # the option does change the descriptors
  single = ddl_jax.describe(model, variables, img[1], shift_average=True)
  np.testing.assert_allclose(np.asarray(single), got[1], atol=1e-6)


def test_describe_rejects_bad_input(tiny_model):
  model, variables = tiny_model
  with pytest.raises(ValueError, match="uint8"):
    ddl_jax.describe(model, variables, np.zeros((1, 8, 8, 3), np.float32))
  with pytest.raises(ValueError, match="empty"):
    ddl_jax.describe(model, variables, np.zeros((0, 8, 8, 3), np.uint8))
  for shape in [
    (2, 8, 8),
    (2, 8, 8, 4),
    (8, 8),
    (1, 2, 8, 8, 3),
  ]:  # grey batch, RGBA, one grey, 5-D
    with pytest.raises(ValueError, match=rf"got shape \({shape[0]}, "):
      ddl_jax.describe(model, variables, np.zeros(shape, np.uint8))


def test_cross_device_bn_axis_name_matches_global_batch(tiny_model):
  """BN with axis_name over 2 vmapped shards == BN on the whole batch."""
  model, variables = tiny_model
  x = jax.random.normal(jax.random.PRNGKey(0), (4, 8, 8, 3))
  whole, st = jax.jit(lambda v, x: model.apply(v, x, train=True, mutable=["batch_stats"]))(
    variables, x
  )
  sharded = FCDenseNet(**TINY, axis_name="d")
  out, st2 = jax.jit(
    jax.vmap(
      lambda xs: sharded.apply(variables, xs, train=True, mutable=["batch_stats"]), axis_name="d"
    )
  )(x.reshape(2, 2, 8, 8, 3))
  np.testing.assert_allclose(np.asarray(out).reshape(whole.shape), np.asarray(whole), atol=1e-5)
  a = jax.tree_util.tree_leaves(st)
  b = [l[0] for l in jax.tree_util.tree_leaves(st2)]
  for u, v in zip(a, b):
    np.testing.assert_allclose(np.asarray(v), np.asarray(u), atol=1e-5, rtol=1e-5)


def test_precision_option_is_checked_and_float32_on_the_cpu():
  import dataclasses

  from ddl_jax import ops

  assert ops.precision_name("auto") == "highest"  # the CPU backend
  assert ops.resolve_precision("High") == jax.lax.Precision.HIGH
  with pytest.raises(ValueError, match="precision must be one of"):
    ops.precision_name("fp8")
  model = ddl_jax.FCDenseNet(**TINY)
  variables = ddl_jax.init_variables(model, seed=0)
  x = jax.random.uniform(jax.random.PRNGKey(1), (1, 32, 32, 3))
  ref = model.apply(variables, x)
  for p in ("highest", "default"):  # XLA:CPU computes float32 products either way
    out = dataclasses.replace(model, precision=p).apply(variables, x)
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=1e-6)
  with pytest.raises(ValueError, match="precision"):
    dataclasses.replace(model, precision="fp8").apply(variables, x)
