"""PyTorch re-statements of the three model families, shared by the parity tests and the
train-step benchmark (``benchmarks/train_step.py``).

Two parts:

1. **Text2Loc reference** (``Coarse``, ``Fine``, ``PointNet2``, ...): an independent pure-torch
   re-statement of Text2Loc's ``CellRetrievalNetwork`` / ``CrossMatch`` forward (docs/reference.md,
   B.1, B.2, B.4, B.5), sequence-first as the originals, from the cached T5 features on, with
   PointNet++ run per object and per point in Python (PyG 1.7.2 / torch-cluster CUDA rules). It is
   slow by construction and used only by ``tests/test_models_parity.py`` (``reference_quirks``).
   Widths: ``W`` (T5 width) and ``HEADS`` below.

2. **Dense torch models** (``TorchCoarse``, ``TorchFine``; ``torch_model(cfg, stage)``): the math of
   ``mambaplace_jax.models`` for every family (``text2loc``, ``mambaplace``,
   ``mambaplace_release``) and the default ``reference_quirks=False`` path, written the way one would
   write it in PyTorch to train it: batch-first ``torch.nn`` transformer layers with key padding
   masks, ``mambapy.mamba.MambaBlock`` for Mamba-1 (its parameters and its parallel scan;
   a masked position gets delta = 0, so it leaves the state unchanged, and zero input / output, as
   ours), HF ``transformers`` ``Mamba2Mixer`` (its torch path) for the release's Mamba-2, a batched
   PointNet++ with the same sampling / neighbourhood rules as ``mambaplace_jax.nn.pointnet`` (FPS,
   first 32 radius neighbours in index order, the PointConv self-loop quirk, the factorised first
   Linear, per-cell train-mode BatchNorm statistics), masked train-mode BatchNorm statistics and
   masked max pools. Parameter names are our NNX paths, so a state dict loads into our models with
   ``mambaplace_jax.convert.load_torch_state`` and ``models.conversion_kwargs`` (strict).
   Inputs are our batch dicts as torch tensors (``to_torch_batch``). Losses: ``coarse_loss`` /
   ``fine_loss`` are ``train.losses`` re-stated.

Not re-stated: ``text.tam_head`` other than ``none`` and ``reference_quirks=True`` (``torch_model``
refuses them), and nothing here is a PyTorch *original*: the released codes are what docs/reference.md
describes; these are re-statements of what our models compute, for timing the same math.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

W, HEADS = 32, 4  # T5 width and heads of the Text2Loc reference part (the parity test's sizes)
NUM_MEAN, NUM_STD = 1826.6844940968194, 2516.8905096993817


# ============================================================================= 1. Text2Loc reference


def get_mlp(channels, final_relu=True):
    blocks = []
    for i in range(1, len(channels)):
        layers = [nn.Linear(channels[i - 1], channels[i]), nn.BatchNorm1d(channels[i])]
        if final_relu or i < len(channels) - 1:
            layers.append(nn.ReLU())
        blocks.append(nn.Sequential(*layers))
    return nn.Sequential(*blocks)


class SA(nn.Module):
    def __init__(self, ratio, r, channels):
        super().__init__()
        self.ratio, self.r = ratio, r
        self.point_conv = nn.Module()
        self.point_conv.local_nn = get_mlp(channels)


class GA(nn.Module):
    def __init__(self, channels):
        super().__init__()
        self.mlp = get_mlp(channels)


def sqd(a, b):
    d = a - b
    return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]


class PointNet2(nn.Module):
    """models/pointcloud/pointnet2.py with PyG 1.7.2 / torch-cluster CUDA semantics, FPS start 0."""

    def __init__(self):
        super().__init__()
        self.sa1 = SA(0.5, 0.2, [6, 32, 64])
        self.sa2 = SA(0.5, 0.3, [67, 128, 128])
        self.sa3 = SA(0.5, 0.4, [131, 256, 256])
        self.ga = GA([259, 512, 1024])
        self.lin1, self.lin2 = nn.Linear(1024, 512), nn.Linear(512, 256)
        self.class_classifier, self.color_classifier = nn.Linear(256, 22), nn.Linear(256, 8)

    def forward(self, xyz, rgb):  # one PyG batch = the objects of one cell: (O, P, 3)
        n_obj, p, _ = xyz.shape
        pos, x = xyz.reshape(-1, 3), rgb.reshape(-1, 3)
        batch = torch.arange(n_obj).repeat_interleave(p)
        for sa in (self.sa1, self.sa2, self.sa3):
            subset = []
            for o in range(n_obj):  # fps(pos, batch, 0.5), per object
                members = (batch == o).nonzero().squeeze(1)
                q = pos[members]
                dist = torch.full((len(members),), float("inf"))
                out = [0]
                for _ in range(int(np.ceil(len(members) * sa.ratio)) - 1):
                    dist = torch.minimum(dist, sqd(q, q[out[-1]]))
                    out.append(int(torch.argmax(dist)))
                subset.append(members[out])
            subset = torch.cat(subset)
            pos_y, batch_y = pos[subset], batch[subset]
            src, tgt = [], []
            for qi in range(len(subset)):  # radius: first 32 in index order with d < r^2
                cand = (batch == batch_y[qi]).nonzero().squeeze(1)
                nb = cand[sqd(pos[cand], pos_y[qi]) < sa.r * sa.r][:32]
                src += nb.tolist()
                tgt += [qi] * len(nb)
            src, tgt = torch.tensor(src), torch.tensor(tgt)
            keep = src != tgt  # PointNetConv: remove_self_loops, add_self_loops(#targets)
            loops = torch.arange(len(subset))
            src, tgt = torch.cat([src[keep], loops]), torch.cat([tgt[keep], loops])
            msg = sa.point_conv.local_nn(torch.cat([x[src], pos[src] - pos_y[tgt]], dim=1))
            agg = torch.full((len(subset), msg.shape[1]), float("-inf"))
            x = agg.scatter_reduce(0, tgt[:, None].expand_as(msg), msg, reduce="amax")
            pos, batch = pos_y, batch_y
        h = self.ga.mlp(torch.cat([x, pos], dim=1))
        f0 = torch.stack([h[batch == o].max(0).values for o in range(n_obj)])
        return torch.relu(self.lin2(torch.relu(self.lin1(f0))))  # features2


class ObjectEncoder(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.class_embedding = nn.Embedding(23, d, padding_idx=0)  # unused, in the checkpoints
        self.color_embedding = nn.Embedding(8, d, padding_idx=0)
        self.pos_encoder = get_mlp([3, 64, d])
        self.color_encoder = get_mlp([3, 64, d])
        self.num_encoder = get_mlp([1, 64, d])
        self.pointnet = PointNet2()
        self.mlp_pointnet = get_mlp([256, d])
        self.mlp_merge = get_mlp([4 * d, d])

    def forward(self, cells):
        """cells: list of dicts (xyz, rgb (O, P, 3), color, center (O, 3), num (O,)) -> (sum O, d)."""
        cat = lambda k: torch.cat([c[k] for c in cells])
        f = self.mlp_pointnet(torch.cat([self.pointnet(c["xyz"], c["rgb"]) for c in cells]))
        embs = [f, self.color_encoder(cat("color")), self.pos_encoder(cat("center")),
                self.num_encoder((cat("num")[:, None] - NUM_MEAN) / NUM_STD)]
        return self.mlp_merge(torch.cat([nn.functional.normalize(e, dim=-1) for e in embs], dim=-1))


class LanguageEncoder(nn.Module):
    """From T5 last_hidden_state (B*6, L, W) on (steps 4-7 of docs/reference.md, B.2)."""

    def __init__(self, d, is_fine):
        super().__init__()
        self.is_fine = is_fine
        self.intra_module = nn.ModuleList([nn.TransformerEncoderLayer(W, HEADS, dim_feedforward=4 * W)])
        self.inter_mlp = get_mlp([W, d], final_relu=False)
        if not is_fine:
            self.inter_module = nn.ModuleList([nn.TransformerEncoderLayer(d, HEADS, dim_feedforward=4 * d)])

    def forward(self, t5, batch_size):
        x = t5.permute(1, 0, 2)
        for layer in self.intra_module:
            x = layer(x)
        x = x.permute(1, 0, 2).max(dim=1)[0]
        x = self.inter_mlp(x).view(batch_size, 6, -1)
        if self.is_fine:
            return x
        x = x.permute(1, 0, 2)
        for layer in self.inter_module:
            x = x + layer(x)
        return x.max(dim=0)[0]


class Coarse(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.object_encoder = ObjectEncoder(d)
        self.obj_inter_module = nn.ModuleList(
            [nn.TransformerEncoderLayer(d, HEADS, dim_feedforward=2 * d) for _ in range(2)])
        self.language_encoder = LanguageEncoder(d, is_fine=False)

    def encode_text(self, t5, b):
        return nn.functional.normalize(self.language_encoder(t5, b))

    def encode_objects(self, cells):
        emb = nn.functional.normalize(self.object_encoder(cells), dim=-1)
        x = torch.zeros(len(cells), 28, emb.shape[-1])
        start = 0
        for i, c in enumerate(cells):
            n = len(c["num"])
            x[i, : min(n, 28)] = emb[start : start + min(n, 28)]
            start += n
        x = x.permute(1, 0, 2)
        for layer in self.obj_inter_module:
            x = layer(x)
        return nn.functional.normalize(x.max(dim=0)[0])


class Fine(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.object_encoder = ObjectEncoder(d)
        self.language_encoder = LanguageEncoder(d, is_fine=True)
        self.mlp_offsets = nn.Sequential(nn.Linear(d, d // 2), nn.ReLU(), nn.Linear(d // 2, 2))
        dec = lambda: nn.TransformerDecoderLayer(d_model=d, nhead=HEADS, dim_feedforward=4 * d)
        self.cross_hints = nn.ModuleList([dec() for _ in range(2)])
        self.cross_objects = nn.ModuleList([dec() for _ in range(2)])

    def forward(self, cells, t5):
        b, m = len(cells), len(cells[0]["num"])
        h = self.language_encoder(t5, b)
        o = nn.functional.normalize(self.object_encoder(cells).reshape(b, m, -1), dim=-1)
        desc0, desc1 = o.transpose(0, 1), h.transpose(0, 1)
        for i in range(2):
            desc0 = self.cross_objects[i](desc0, desc1)
            desc1 = self.cross_hints[i](desc1, desc0)
        return self.mlp_offsets(desc1.max(dim=0)[0])




def randomize(module, seed):
    """Non-trivial weights, BatchNorm affine parameters and running statistics; eval mode."""
    g = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, nn.BatchNorm1d):
            c = m.num_features
            m.weight.data = torch.rand(c, generator=g) + 0.5
            m.bias.data = torch.randn(c, generator=g) * 0.1
            m.running_mean.data = torch.randn(c, generator=g) * 0.2
            m.running_var.data = torch.rand(c, generator=g) * 1.5 + 0.5
        if isinstance(m, nn.MultiheadAttention):
            m.in_proj_bias.data = torch.randn_like(m.in_proj_bias) * 0.1
    return module.eval()


# ============================================================================= 2. dense torch models


def l2n(x, dim=-1, eps=1e-12):
    """``models.l2_normalize``: x / max(||x||, eps)."""
    return x * torch.rsqrt(torch.clamp((x * x).sum(dim, keepdim=True), min=eps * eps))


def masked_max(x, mask, dim):
    """``nn.pool.max_pool``: max over ``dim`` where mask (x.shape[:-1]) is True, 0 where none is;
    ``torch.max(dim)`` gradient (to the arg-max). ``mask=None``: the plain max."""
    if mask is None:
        return x.max(dim).values
    m = mask.unsqueeze(-1)
    out = x.masked_fill(~m, float("-inf")).max(dim).values
    return torch.where(m.any(dim), out, torch.zeros((), dtype=x.dtype))


class BatchNorm(nn.BatchNorm1d):
    """``nn.mlp.BatchNorm1d``: torch BatchNorm1d over the last axis; in train mode rows where
    ``mask`` is False stay out of the statistics (two-pass variance, unbiased running variance,
    running statistics unchanged without any valid row)."""

    def forward(self, x, mask=None):
        c = self.num_features
        flat = x.reshape(-1, c)
        if not self.training or mask is None:
            return F.batch_norm(flat, self.running_mean, self.running_var, self.weight, self.bias,
                                self.training, self.momentum, self.eps).reshape(x.shape)
        w = mask.reshape(-1, 1).to(x.dtype)
        n = w.sum()
        mean = (w * flat).sum(0) / n.clamp(min=1.0)
        var = (w * (flat - mean) ** 2).sum(0) / n.clamp(min=1.0)
        self._update(mean, var * (n / (n - 1.0).clamp(min=1.0)), n > 0)
        return ((flat - mean) * torch.rsqrt(var + self.eps) * self.weight + self.bias).reshape(x.shape)

    @torch.no_grad()
    def _update(self, mean, unbiased, ok):
        m = self.momentum
        self.running_mean.copy_(torch.where(ok, (1 - m) * self.running_mean + m * mean, self.running_mean))
        self.running_var.copy_(torch.where(ok, (1 - m) * self.running_var + m * unbiased, self.running_var))

    def forward_grouped(self, x, mask, group_valid):
        """Train mode with statistics per group (PointNet's cells, ``pointnet._cell_statistics``):
        x (G, R, C), mask (G, R); running statistics take one momentum step per valid group, in order."""
        w = mask.unsqueeze(-1).to(x.dtype)
        n = w.sum(1)  # (G, 1)
        mean = (w * x).sum(1) / n.clamp(min=1.0)  # (G, C)
        var = (w * (x - mean[:, None]) ** 2).sum(1) / n.clamp(min=1.0)
        with torch.no_grad():
            m = self.momentum
            v = group_valid.to(x.dtype)
            after = torch.flip(torch.cumsum(torch.flip(v, [0]), 0), [0]) - v  # valid groups after g
            coef = v * m * (1 - m) ** after
            keep = (1 - m) ** v.sum()
            unbiased = var * (n / (n - 1.0).clamp(min=1.0))
            self.running_mean.copy_(keep * self.running_mean + (coef[:, None] * mean).sum(0))
            self.running_var.copy_(keep * self.running_var + (coef[:, None] * unbiased).sum(0))
        return (x - mean[:, None]) * torch.rsqrt(var[:, None] + self.eps) * self.weight + self.bias


class MLP(nn.Sequential):
    """``nn.mlp.MLP`` (``get_mlp`` / ``get_mlp2``): blocks Linear -> BatchNorm [-> ReLU]; keys
    ``<i>.0.*`` / ``<i>.1.*``."""

    def __init__(self, channels, final_relu=True):
        n = len(channels) - 1
        blocks = []
        for i in range(n):
            layers = [nn.Linear(channels[i], channels[i + 1]), BatchNorm(channels[i + 1])]
            if final_relu or i < n - 1:
                layers.append(nn.ReLU())
            blocks.append(nn.Sequential(*layers))
        super().__init__(*blocks)

    @staticmethod
    def _block_rest(block, h, mask, grouped=None):
        bn = block[1]
        h = bn.forward_grouped(h, mask, grouped) if grouped is not None else bn(h, mask)
        return torch.relu(h) if len(block) > 2 else h

    def forward(self, x, mask=None):
        for block in self:
            x = self._block_rest(block, block[0](x), mask)
        return x

    def forward_grouped(self, x, mask, group_valid, skip_first_linear=False):
        """Train mode, per-group statistics; x (G, R, C). With ``skip_first_linear`` x is already
        the first Linear's output."""
        for i, block in enumerate(self):
            h = x if (i == 0 and skip_first_linear) else block[0](x)
            x = self._block_rest(block, h, mask, group_valid)
        return x


def encoder_layer(d, heads, ff, dropout):
    return nn.TransformerEncoderLayer(d, heads, ff, dropout, batch_first=True)


def decoder_layer(d, heads, ff, dropout):
    return nn.TransformerDecoderLayer(d, heads, ff, dropout, batch_first=True)


def _kpm(mask):
    """Our True-valid mask -> torch's True-ignore key padding mask."""
    return None if mask is None else ~mask


# ----------------------------------------------------------------------------- Mamba


def mambapy_mixer(d_model, d_state, d_conv, expand):
    """The masked mambapy Mamba-1 block our ``nn.mamba.Mamba`` maps name for name."""
    from mambapy.mamba import MambaConfig

    return _masked_mambapy_class()(MambaConfig(d_model=d_model, n_layers=1, d_state=d_state,
                                               d_conv=d_conv, expand_factor=expand, pscan=True))


@functools.lru_cache(maxsize=None)
def _masked_mambapy_class():
    from mambapy.mamba import MambaBlock as _MambapyBlock

    class _Masked(_MambapyBlock):
        """mambapy's ``MambaBlock`` (pscan) with our mask rule (``nn.mamba.Mamba.__call__``):
        masked inputs are zeroed before ``in_proj`` and after the conv, their delta is 0 (the
        state is left unchanged) and their outputs are 0. ``mask=None``: mambapy's own forward."""

        def forward(self, x, mask=None):
            if mask is None:
                return super().forward(x)
            m = mask.unsqueeze(-1).to(x.dtype)
            length = x.shape[1]
            xi, z = self.in_proj(x * m).chunk(2, dim=-1)
            xi = self.conv1d(xi.transpose(1, 2))[:, :, :length].transpose(1, 2)
            xi = F.silu(xi) * m
            A = -torch.exp(self.A_log.float())
            cfg = self.config
            delta, B, C = torch.split(self.x_proj(xi), [cfg.dt_rank, cfg.d_state, cfg.d_state], dim=-1)
            delta = F.softplus(delta @ self.dt_proj.weight.T + self.dt_proj.bias) * m
            y = self.selective_scan(xi, delta, A, B, C, self.D.float())
            return self.out_proj(y * F.silu(z)) * m

    return _Masked


class MambaBlock(nn.Module):
    """``models.common.MambaBlock``: ``mixer(norm(x))`` [+ x]; keys ``norm.*``, ``mixer.*``."""

    def __init__(self, d, mc):
        super().__init__()
        self.norm = nn.LayerNorm(d, eps=1e-5)
        self.mixer = mambapy_mixer(d, mc.d_state, mc.d_conv, mc.expand)

    def forward(self, x, mask=None, residual=True):
        y = self.mixer(self.norm(x), mask)
        return x + y if residual else y


def hf_mamba2(d, m2):
    """HF ``Mamba2Mixer`` (torch path) with the release's Mamba-2 sizes (``nn.mamba.Mamba2``)."""
    from transformers import Mamba2Config
    from transformers.models.mamba2.modeling_mamba2 import Mamba2Mixer

    inner = m2.expand * d
    cfg = Mamba2Config(hidden_size=d, num_heads=inner // m2.headdim, head_dim=m2.headdim,
                       expand=m2.expand, state_size=m2.d_state, n_groups=1, conv_kernel=m2.d_conv,
                       num_hidden_layers=1, vocab_size=32)
    return Mamba2Mixer(cfg, layer_idx=0)


# ----------------------------------------------------------------------------- PointNet++


def _sqd(a, b):
    d = a - b
    return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]


@torch.no_grad()
def farthest_point_sample(pos, n_samples, start):
    """pos (M, N, 3), start (M,) -> (M, n_samples) (``pointnet.farthest_point_sample``)."""
    m, n, _ = pos.shape
    rows = torch.arange(m)
    dist = torch.full((m, n), float("inf"), dtype=pos.dtype)
    last, out = start, [start]
    for _ in range(n_samples - 1):
        dist = torch.minimum(dist, _sqd(pos, pos[rows, last][:, None]))
        last = torch.argmax(dist, dim=-1)  # first maximum
        out.append(last)
    return torch.stack(out, 1)


@torch.no_grad()
def radius_neighbors(pos_src, pos_q, r, k=32):
    """First ``k`` source points in index order with d^2 < r^2: idx, valid (M, Q, K)."""
    n = pos_src.shape[1]
    inside = _sqd(pos_q[:, :, None], pos_src[:, None]) < torch.tensor(float(r) * float(r), dtype=pos_src.dtype)
    count = torch.cumsum(inside.to(torch.int32), -1)
    ks = torch.arange(1, k + 1, dtype=torch.int32)
    flat = count.reshape(-1, n)
    idx = torch.searchsorted(flat, ks.expand(flat.shape[0], k).contiguous(), side="left")
    idx = idx.reshape(count.shape[:-1] + (k,))
    valid = count[..., -1:] >= ks
    return torch.where(valid, idx, torch.zeros((), dtype=idx.dtype)), valid


class SetAbstraction(nn.Module):
    def __init__(self, ratio, r, channels):
        super().__init__()
        self.ratio, self.r = ratio, r
        self.point_conv = nn.Module()
        self.point_conv.local_nn = MLP(channels)

    def forward(self, x, pos, obj_mask, start):
        g, o, n, c = x.shape
        s = int(np.ceil(np.float32(n) * np.float32(self.ratio)))
        flat = pos.reshape(g * o, n, 3)
        sel = farthest_point_sample(flat, s, start.reshape(g * o))
        pos_t = torch.gather(flat, 1, sel[..., None].expand(-1, -1, 3))
        nbr, nbr_valid = radius_neighbors(flat, pos_t, self.r)
        k = nbr.shape[-1]
        pos_t = pos_t.reshape(g, o, s, 3)
        nbr, nbr_valid = nbr.reshape(g, o, s, k), nbr_valid.reshape(g, o, s, k)
        # PointNetConv's self-loop quirk (``pointnet.point_conv_neighbors``), group-global indices
        obj = torch.arange(o)[:, None, None]
        glob = obj * n + nbr
        target = (obj * s + torch.arange(s)[None, :, None]).expand(g, o, s, 1)
        dup = (nbr_valid & (glob == target)).any(-1, keepdim=True)
        idx = torch.cat([glob, target], -1)
        valid = torch.cat([nbr_valid, ~dup], -1)
        # first Linear factorised: per point, gathered per edge (``point_conv_first_linear``)
        local_nn = self.point_conv.local_nn
        lin = local_nn[0][0]
        w_x, w_p = lin.weight[:, :c].T, lin.weight[:, c:].T
        src = (x @ w_x + pos @ w_p).reshape(g, o * n, -1)
        h = torch.gather(src, 1, idx.reshape(g, -1, 1).expand(-1, -1, src.shape[-1]))
        h = h.reshape(idx.shape + (-1,)) - (pos_t @ w_p)[..., None, :] + lin.bias
        if self.training:
            rows = valid & obj_mask[:, :, None, None]
            hh = local_nn.forward_grouped(h.reshape(g, -1, h.shape[-1]), rows.reshape(g, -1),
                                          obj_mask.any(1), skip_first_linear=True)
            h = hh.reshape(h.shape[:-1] + (-1,))
        else:
            for i, block in enumerate(local_nn):
                h = MLP._block_rest(block, h if i == 0 else block[0](h), None)
        return masked_max(h, valid, -2), pos_t


class GlobalAbstraction(nn.Module):
    def __init__(self, channels):
        super().__init__()
        self.mlp = MLP(channels)

    def forward(self, x, pos, obj_mask):
        h = torch.cat([x, pos], -1)
        if self.training:
            g, o, s, c = h.shape
            rows = obj_mask[:, :, None].expand(g, o, s)
            h = self.mlp.forward_grouped(h.reshape(g, -1, c), rows.reshape(g, -1), obj_mask.any(1))
            h = h.reshape(g, o, s, -1)
        else:
            h = self.mlp(h)
        return h.max(-2).values


class PointNet2Dense(nn.Module):
    """``nn.pointnet.PointNet2`` on (G, O, P, 3) groups (cells), batched; returns features2."""

    def __init__(self, num_classes=22, num_colors=8):
        super().__init__()
        self.sa1 = SetAbstraction(0.5, 0.2, [6, 32, 64])
        self.sa2 = SetAbstraction(0.5, 0.3, [67, 128, 128])
        self.sa3 = SetAbstraction(0.5, 0.4, [131, 256, 256])
        self.ga = GlobalAbstraction([259, 512, 1024])
        self.lin1, self.lin2 = nn.Linear(1024, 512), nn.Linear(512, 256)
        self.class_classifier = nn.Linear(256, num_classes)
        self.color_classifier = nn.Linear(256, num_colors)

    def forward(self, xyz, rgb, object_mask, fps_start=None):
        g, o, p, _ = xyz.shape
        if fps_start is None:
            fps_start = torch.zeros((3, g, o), dtype=torch.int64)
        order = torch.argsort((~object_mask).to(torch.int8), dim=1, stable=True)

        def take(a):
            return torch.gather(a, 1, order.reshape(order.shape + (1,) * (a.ndim - 2)).expand_as(a))

        xyz, rgb, mask = take(xyz), take(rgb), take(object_mask)
        starts = [take(s) for s in fps_start]
        x, pos = rgb, xyz
        for sa, start in zip((self.sa1, self.sa2, self.sa3), starts):
            x, pos = sa(x, pos, mask, start)
        f2 = torch.relu(self.lin2(torch.relu(self.lin1(self.ga(x, pos, mask)))))
        f2 = torch.where(mask[..., None], f2, torch.zeros((), dtype=f2.dtype))
        inv = torch.argsort(order, dim=1)
        return torch.gather(f2, 1, inv[..., None].expand_as(f2))


def random_fps_start(shape, num_points, ratio=0.5):
    sizes = [num_points]
    for _ in range(2):
        sizes.append(int(np.ceil(np.float32(sizes[-1]) * np.float32(ratio))))
    return torch.stack([torch.randint(0, n, shape) for n in sizes])


# ----------------------------------------------------------------------------- encoders


class TorchObjectEncoder(nn.Module):
    """``models.object_encoder.ObjectEncoder`` (default: all four features)."""

    def __init__(self, cfg, d):
        super().__init__()
        from mambaplace_jax.data.scene import CLASSES, KNOWN_CLASSES

        self.cfg = cfg
        self.features = [f for f in ("class", "color", "position", "num") if f in cfg.object_features]
        use = self.features.__contains__
        if use("class") and not cfg.class_embed:
            self.pointnet = PointNet2Dense(cfg.num_classes, cfg.num_colors)
            self.mlp_pointnet = MLP([256, d])
        if use("class") and cfg.class_embed:
            self.class_embedding = nn.Embedding(len(CLASSES) + 1, d)
            self.register_buffer("class_index", torch.tensor(
                [KNOWN_CLASSES.index(c) + 1 for c in CLASSES]), persistent=False)
        if use("color"):
            self.color_encoder = MLP([3, 64, d])
        if use("position"):
            self.pos_encoder = MLP([3, 64, d])
        if use("num"):
            self.num_encoder = MLP([1, 64, d])
        self.mlp_merge = MLP([len(self.features) * d, d])

    def forward(self, batch, object_mask):
        cfg, feats, use = self.cfg, [], self.features.__contains__
        if use("class") and cfg.class_embed:
            feats.append(self.class_embedding(self.class_index[batch["object_label"]]))
        elif use("class"):
            rgb = batch["rgb"] if use("color") else torch.zeros_like(batch["rgb"])
            start = None
            if self.training and cfg.pointnet.fps_start == "random":
                start = random_fps_start(batch["xyz"].shape[:2], batch["xyz"].shape[2])
            f2 = self.pointnet(batch["xyz"], rgb, object_mask, start)
            feats.append(self.mlp_pointnet(f2, object_mask))
        if use("color"):
            feats.append(self.color_encoder(batch["object_color"], object_mask))
        if use("position"):
            feats.append(self.pos_encoder(batch["object_center"], object_mask))
        if use("num"):
            num = (batch["object_num_points"][..., None] - cfg.num_points_mean) / cfg.num_points_std
            feats.append(self.num_encoder(num, object_mask))
        feats = [l2n(f) for f in feats]
        if len(feats) == 1:
            return feats[0]
        return self.mlp_merge(torch.cat(feats, -1), object_mask)


class TorchLanguageEncoder(nn.Module):
    """``models.language_encoder.LanguageEncoder`` (HTM / TAM / release Mamba-2)."""

    def __init__(self, cfg, d, is_fine):
        super().__init__()
        self.cfg, self.is_fine = cfg, is_fine
        t, w = cfg.text, cfg.text.word_dim
        if t.backbone == "embedding":
            self.embedding = nn.Embedding(t.vocab_size, w)
        self.intra_module = nn.ModuleList(
            [encoder_layer(w, t.intra_heads, 4 * w, cfg.dropout) for _ in range(t.intra_layers)])
        self.inter_mlp = MLP([w, d], final_relu=False)
        if not is_fine:
            if cfg.family == "mambaplace_release":
                self.mamba_layer_inter = hf_mamba2(d, cfg.mamba2)
            if cfg.family == "mambaplace" and t.tam_mamba:
                self.tam_block = MambaBlock(d, cfg.mamba)
            self.inter_module = nn.ModuleList(
                [encoder_layer(d, t.inter_heads, 4 * d, cfg.dropout) for _ in range(t.inter_layers)])

    def hint_tokens(self, batch):
        if self.cfg.text.backbone == "t5":
            x, mask = batch["hint_t5"], batch["hint_t5_mask"]
        else:
            x, mask = self.embedding(batch["hint_ids"]), batch["hint_mask"]
        b, h, t, w = x.shape
        x, mask = x.reshape(b * h, t, w), mask.reshape(b * h, t)
        for layer in self.intra_module:
            x = layer(x, src_key_padding_mask=_kpm(mask))
        x = masked_max(x, mask, 1).reshape(b, h, w)
        rows = batch["valid"][:, None].expand(b, h) if "valid" in batch else None
        return self.inter_mlp(x, rows)

    def forward(self, batch):
        x = self.hint_tokens(batch)
        tam = self.cfg.family == "mambaplace"
        if hasattr(self, "tam_block"):
            x = self.tam_block(x, None, residual=True)
        if hasattr(self, "mamba_layer_inter"):
            x = self.mamba_layer_inter(x)
        residual = self.cfg.text.tam_residual_attention if tam else True
        for layer in self.inter_module:
            y = layer(x)
            x = x + y if residual else y
        return l2n(x.max(1).values)


class TorchCellEncoder(nn.Module):
    """``models.cell_encoder.CellEncoder`` (transformer / PCM / release Mamba)."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        d, c = cfg.coarse_embed_dim, cfg.cell
        if cfg.family == "text2loc":
            self.obj_inter_module = nn.ModuleList(
                [encoder_layer(d, c.heads, c.ff_dim, cfg.dropout) for _ in range(c.transformer_layers)])
        elif cfg.family == "mambaplace_release":
            self.layers = MambaBlock(d, cfg.mamba)
        else:
            self.pcm_blocks = nn.ModuleList([MambaBlock(d, cfg.mamba) for _ in range(c.pcm_blocks)])

    def forward(self, x, mask):
        slots = self.cfg.cell.slots
        x, mask = x[:, :slots], mask[:, :slots]
        if self.cfg.family == "text2loc":
            for layer in self.obj_inter_module:
                x = layer(x, src_key_padding_mask=_kpm(mask))
        elif self.cfg.family == "mambaplace_release":
            x = self.layers(x, mask, residual=False)
        else:
            for block in self.pcm_blocks:
                x = block(x, mask, residual=self.cfg.cell.pcm_residual)
        return l2n(masked_max(x, mask, 1))


def _rows(batch, mask_objects=True):
    rows = batch["object_mask"] if mask_objects else torch.ones_like(batch["object_mask"])
    if "valid" in batch:
        rows = rows & batch["valid"][:, None]
    return rows


class TorchCoarse(nn.Module):
    """``models.coarse.CoarseModel``: ``forward(batch) -> (text (B, D), cells (B, D))``."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.object_encoder = TorchObjectEncoder(cfg, cfg.coarse_embed_dim)
        self.language_encoder = TorchLanguageEncoder(cfg, cfg.coarse_embed_dim, is_fine=False)
        self.cell_encoder = TorchCellEncoder(cfg)

    def encode_text(self, batch):
        return self.language_encoder(batch)

    def encode_cells(self, batch):
        objects = self.object_encoder(batch, _rows(batch))
        return self.cell_encoder(l2n(objects), batch["object_mask"])

    def forward(self, batch):
        return self.encode_text(batch), self.encode_cells(batch)


class TorchFine(nn.Module):
    """``models.fine.FineModel`` (ccat / ccam / ccam_release): ``forward(batch) -> (B, 2)``."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        d, f = cfg.fine_embed_dim, cfg.fine
        self.fusion = cfg.fine_fusion
        self.object_encoder = TorchObjectEncoder(cfg, d)
        self.language_encoder = TorchLanguageEncoder(cfg, d, is_fine=True)
        dec = lambda: decoder_layer(d, f.heads, f.ff_dim, cfg.dropout)  # noqa: E731
        if self.fusion == "ccam":
            self.cross_objects = nn.ModuleList([dec() for _ in range(f.mamba_blocks + 1)])
            self.mamba_blocks = nn.ModuleList([MambaBlock(d, cfg.mamba) for _ in range(f.mamba_blocks)])
        else:
            self.cross_objects = nn.ModuleList([dec() for _ in range(f.decoder_layers)])
            self.cross_hints = nn.ModuleList([dec() for _ in range(f.decoder_layers)])
            if self.fusion == "ccam_release":
                self.layers = MambaBlock(d, cfg.mamba)
        self.mlp_offsets = nn.Sequential(nn.Linear(d, d // 2), nn.ReLU(), nn.Linear(d // 2, 2))

    def forward(self, batch):
        o = l2n(self.object_encoder(batch, _rows(batch)))
        h = self.language_encoder.hint_tokens(batch)
        omask = batch["object_mask"]
        kpm = _kpm(omask)
        if self.fusion == "ccam":
            o = self.cross_objects[0](o, h, tgt_key_padding_mask=kpm)
            for i, block in enumerate(self.mamba_blocks):
                o = block(o, omask, residual=True)
                o = self.cross_objects[i + 1](o, h, tgt_key_padding_mask=kpm)
            return self.mlp_offsets(masked_max(o, omask, 1))
        for i in range(len(self.cross_objects)):
            o = self.cross_objects[i](o, h, tgt_key_padding_mask=kpm)
            h = self.cross_hints[i](h, o, memory_key_padding_mask=kpm)
            if i == 0 and self.fusion == "ccam_release":
                h = self.layers(h, None, residual=True)
        return self.mlp_offsets(h.max(1).values)


def torch_model(cfg, stage):
    """The dense torch model of ``stage`` ("coarse" | "fine") for a ``models.ModelConfig``."""
    if cfg.reference_quirks:
        raise ValueError("the dense torch models re-state reference_quirks=False only")
    if cfg.text.tam_head != "none":
        raise ValueError("the dense torch models re-state text.tam_head='none' only")
    return {"coarse": TorchCoarse, "fine": TorchFine}[stage](cfg)


# ----------------------------------------------------------------------------- losses + data


def coarse_loss(text, cells, valid, temperature):
    """``train.losses.contrastive_loss``."""
    s = (l2n(text) @ l2n(cells).T) / temperature
    pair = valid[:, None] & valid[None, :]
    s = s.masked_fill(~pair, float("-inf"))
    diag = torch.diagonal(s)
    lse_rows = torch.logsumexp(torch.where(valid[:, None], s, torch.zeros(())), 1)
    lse_cols = torch.logsumexp(torch.where(valid[None, :], s, torch.zeros(())), 0)
    per = torch.where(valid, (lse_rows - diag) + (lse_cols - diag), torch.zeros(()))
    return per.sum() / valid.sum().clamp(min=1)


def fine_loss(pred, target, valid, weight):
    """``train.losses.offset_loss``."""
    err = ((pred - target) ** 2).sum(-1) / pred.shape[-1]
    return weight * torch.where(valid, err, torch.zeros(())).sum() / valid.sum().clamp(min=1)


def to_torch_batch(batch):
    """Our batch dict (numpy / jax arrays) -> torch tensors (ints as int64, bools as bool)."""
    out = {}
    for k, v in batch.items():
        a = np.asarray(v)
        if a.dtype.kind in "iu":
            a = a.astype(np.int64)
        out[k] = torch.from_numpy(np.ascontiguousarray(a))
    return out


def state_dict_numpy(module):
    return {k: v.detach().cpu().numpy() for k, v in module.state_dict().items()}


def random_batch(cfg, stage, batch_size, *, num_points, max_objects=None, token_len=12, t5_len=24,
                 seed=0, invalid_last=False):
    """A random batch in our format for a ``models.ModelConfig`` and stage (numpy arrays).

    Cells hold between half and all of ``max_objects`` (28 coarse / 16 fine) objects, right-padded
    (padding slots hold finite garbage); hints 2..T valid tokens (word ids with the ``embedding``
    backbone, Gaussian features of width ``text.word_dim`` with ``t5``); ``invalid_last`` marks the
    last sample as padding (``valid`` False).
    """
    from mambaplace_jax.data.scene import CLASSES

    r = np.random.default_rng(seed)
    b, p = batch_size, num_points
    m = max_objects or (28 if stage == "coarse" else 16)
    counts = r.integers(max(1, m // 2), m + 1, b)
    mask = np.arange(m)[None] < counts[:, None]
    centre = r.uniform(0.1, 0.9, (b, m, 1, 3))
    spread = r.choice([0.05, 0.2], size=(b, m, 1, 1))
    xyz = (centre + spread * r.uniform(-1, 1, (b, m, p, 3))).astype(np.float32)
    rgb = r.uniform(0, 1, (b, m, p, 3)).astype(np.float32)
    out = dict(xyz=xyz, rgb=rgb, object_mask=mask, object_color=rgb.mean(2),
               object_center=xyz.mean(2), object_num_points=r.integers(20, 5000, (b, m)).astype(np.float32),
               object_label=r.integers(0, len(CLASSES), (b, m)).astype(np.int32),
               valid=np.ones((b,), bool))
    if invalid_last:
        out["valid"][-1] = False
    if cfg.text.backbone == "t5":
        t = t5_len
        out["hint_t5"] = r.normal(size=(b, 6, t, cfg.text.word_dim)).astype(np.float32)
    else:
        t = token_len
        out["hint_ids"] = r.integers(1, cfg.text.vocab_size, (b, 6, t)).astype(np.int32)
    hint_mask = np.arange(t)[None, None] < r.integers(2, t + 1, (b, 6, 1))
    out["hint_t5_mask" if cfg.text.backbone == "t5" else "hint_mask"] = hint_mask
    if stage == "fine":
        out["pose_xy"] = r.uniform(0, 1, (b, 2)).astype(np.float32)
    return out
