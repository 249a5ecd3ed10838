"""PyTorch reference implementations used only to time the authors' approach on this machine.

Written from the architecture description in
`tests/data/original_parity/README.md` (no original code): a lightweight
FC-DenseNet in NCHW, the soft-thresholded response + relative response loss in both
directions, and dense matching that materialises the full `(N, H*W)` response.
"""

from __future__ import annotations

import torch
from torch import nn


class _DenseLayer(nn.Sequential):
  def __init__(self, cin: int, growth: int):
    super().__init__(
      nn.BatchNorm2d(cin), nn.ReLU(inplace=True), nn.Conv2d(cin, growth, 3, padding=1, bias=True)
    )


class _DenseBlock(nn.Module):
  def __init__(self, cin: int, growth: int, n: int, new_only: bool):
    super().__init__()
    self.new_only = new_only
    self.layers = nn.ModuleList(_DenseLayer(cin + j * growth, growth) for j in range(n))

  def forward(self, x):
    new = []
    for layer in self.layers:
      out = layer(x)
      x = torch.cat([x, out], 1)
      new.append(out)
    return torch.cat(new, 1) if self.new_only else x


class _TransitionDown(nn.Sequential):
  def __init__(self, c: int):
    super().__init__(
      nn.BatchNorm2d(c), nn.ReLU(inplace=True), nn.Conv2d(c, c, 1, bias=True), nn.MaxPool2d(2)
    )


class _TransitionUp(nn.Module):
  def __init__(self, c: int):
    super().__init__()
    self.conv = nn.Sequential(
      nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(c, c, 3, padding=1, bias=True)
    )

  def forward(self, x, skip):
    x = self.conv(x)
    h, w = skip.shape[2:]
    dy, dx = (x.shape[2] - h) // 2, (x.shape[3] - w) // 2
    return torch.cat([x[:, :, dy : dy + h, dx : dx + w], skip], 1)


class TorchFCDenseNet(nn.Module):
  """Same layout as `ddl_jax.FCDenseNet` (NCHW)."""

  def __init__(
    self,
    down_blocks=(3, 3, 3, 3, 3),
    up_blocks=(3, 3, 3, 3, 3),
    bottleneck_layers=4,
    growth_rate=10,
    first_conv_channels=16,
    feature_length=256,
    in_channels=3,
  ):
    super().__init__()
    g = growth_rate
    self.firstconv = nn.Conv2d(in_channels, first_conv_channels, 3, padding=1, bias=True)
    c = first_conv_channels
    skips = []
    self.down, self.tdown = nn.ModuleList(), nn.ModuleList()
    for n in down_blocks:
      self.down.append(_DenseBlock(c, g, n, new_only=False))
      c += n * g
      skips.append(c)
      self.tdown.append(_TransitionDown(c))
    self.bottleneck = _DenseBlock(c, g, bottleneck_layers, new_only=True)
    prev = bottleneck_layers * g
    self.tup, self.up = nn.ModuleList(), nn.ModuleList()
    last = len(up_blocks) - 1
    for i, n in enumerate(up_blocks):
      self.tup.append(_TransitionUp(prev))
      c = prev + skips[-1 - i]
      self.up.append(_DenseBlock(c, g, n, new_only=i != last))
      prev = n * g if i != last else c + n * g
    self.final = nn.Conv2d(prev, feature_length, 1, bias=True)

  def forward(self, x):
    x = self.firstconv(x)
    skips = []
    for block, td in zip(self.down, self.tdown):
      x = block(x)
      skips.append(x)
      x = td(x)
    x = self.bottleneck(x)
    for i, (tu, block) in enumerate(zip(self.tup, self.up)):
      x = block(tu(x, skips[-1 - i]))
    x = self.final(x)
    return x / torch.linalg.vector_norm(x, dim=1, keepdim=True)


def rr_loss(src_map, tgt_map, src_idx, tgt_idx, scale=20.0, threshold=0.9, eps=1e-10):
  """Soft-thresholded response of each sampled source vector over the target map, then RR.

  `src_map, tgt_map (B, C, H, W)`, `src_idx, tgt_idx (B, S)` 1D pixel indices.
  """
  b, c, h, w = src_map.shape
  src = src_map.reshape(b, c, h * w)
  tgt = tgt_map.reshape(b, c, h * w)
  v = torch.gather(src, 2, src_idx[:, None, :].expand(b, c, src_idx.shape[1]))  # (B, C, S)
  cos = torch.bmm(v.transpose(1, 2), tgt)  # (B, S, HW)
  e = torch.exp(scale * (0.5 * cos + 0.5 - threshold))
  resp = e / e.sum(-1, keepdim=True)
  resp = resp / resp.sum(-1, keepdim=True)
  g = torch.gather(resp, 2, tgt_idx[:, :, None])[..., 0]
  per = -torch.log(eps + g)
  return per.sum() / (1.0 + per.numel())


def symmetric_rr(map1, map2, idx1, idx2):
  return 0.5 * rr_loss(map2, map1, idx2, idx1) + 0.5 * rr_loss(map1, map2, idx1, idx2)


def full_response_match(map1, map2, keypoints, cycle_threshold=3.0):
  """Full-response dense matching (CHW maps, (N,) 1D keypoints): `(kept, targets_xy)`.

  Materialises the whole `(N, H*W)` forward response as a 1x1 convolution with the
  query vectors as kernels, takes the arg-max, then the same backwards.
  """
  c, h, w = map1.shape
  q = map1.reshape(c, h * w)[:, keypoints].T  # (N, C)
  fwd = torch.nn.functional.conv2d(map2[None], q[:, :, None, None])[0]  # (N, H, W)
  t = fwd.reshape(len(keypoints), -1).argmax(1)
  del fwd
  bq = map2.reshape(c, h * w)[:, t].T
  back = torch.nn.functional.conv2d(map1[None], bq[:, :, None, None])[0]
  r = back.reshape(len(keypoints), -1).argmax(1)
  del back
  kx, ky = keypoints % w, keypoints // w
  rx, ry = r % w, r // w
  d = torch.sqrt(((kx - rx) ** 2 + (ky - ry) ** 2).float())
  kept = torch.nonzero(d < cycle_threshold)[:, 0]
  return kept, torch.stack([t % w, t // w], -1)[kept]
