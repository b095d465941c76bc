"""Text2Loc coarse and fine models vs an independent pure-torch re-statement of the reference.

The torch side below restates Text2Loc's ``CellRetrievalNetwork`` / ``CrossMatch`` forward
(docs/reference.md, B.1, B.2, B.4, B.5) with torch.nn layers, sequence-first as the originals, from the
cached T5 features on (T5 itself is not part of the checkpoints). Its state_dict is loaded into our
models through ``mambaplace_jax.convert`` with the family's rename / ignore tables, strictly.
PointNet++ follows the CUDA rules (first 32 radius neighbours in index order, the PointConv
self-loop quirk) with FPS starting at point 0; point counts are small to keep it fast.
Eval mode, reference_quirks=True, fp32, tolerance 1e-4 (composite modules).
"""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
nn = torch.nn

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from flax import nnx  # noqa: E402

from mambaplace_jax.config import base_config  # noqa: E402
from mambaplace_jax.convert import load_torch_state  # noqa: E402
from mambaplace_jax.models import ModelConfig, build_model, conversion_kwargs  # noqa: E402

pytestmark = pytest.mark.torch

QUIRKS = True
W, D, HEADS, P = 32, 32, 4, 8  # T5 width, embed dim, heads, points per object
NUM_MEAN, NUM_STD = 1826.6844940968194, 2516.8905096993817


# ----------------------------------------------------------------------------- torch reference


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


# ----------------------------------------------------------------------------- helpers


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


def jax_model(stage):
    c = base_config("text2loc", "tiny")
    m = c.model
    m.reference_quirks = QUIRKS
    m.class_embed = False  # the reference default: PointNet++ class features
    m.coarse_embed_dim = m.fine_embed_dim = D
    m.cell.ff_dim, m.fine.ff_dim = 2 * D, 4 * D
    m.text.backbone, m.text.word_dim = "t5", W
    m.text.intra_heads = m.text.inter_heads = m.cell.heads = m.fine.heads = HEADS
    cfg = ModelConfig.from_config(m)
    return cfg, build_model(cfg, stage, rngs=nnx.Rngs(0))


def load(model, cfg, stage, torch_module):
    sd = {k: v.detach().numpy() for k, v in torch_module.state_dict().items()}
    assert any(k.startswith("object_encoder.class_embedding") for k in sd)
    load_torch_state(model, sd, **conversion_kwargs(cfg, stage))  # strict


def cells_data(counts, seed):
    r = np.random.default_rng(seed)
    cells = []
    for n in counts:
        centre = r.uniform(0.1, 0.9, (n, 1, 3))
        spread = r.choice([0.05, 0.2], size=(n, 1, 1))
        xyz = (centre + spread * r.uniform(-1, 1, (n, P, 3))).astype(np.float32)
        rgb = r.uniform(0, 1, (n, P, 3)).astype(np.float32)
        cells.append(dict(xyz=xyz, rgb=rgb, color=rgb.mean(1), center=xyz.mean(1),
                          num=r.integers(20, 5000, n).astype(np.float32)))
    return cells


def batch_from(cells, m, t5):
    """Our batch format: cells padded to m slots (garbage in the padding)."""
    b = len(cells)
    out = dict(xyz=np.full((b, m, P, 3), 0.5, np.float32), rgb=np.zeros((b, m, P, 3), np.float32),
               object_mask=np.zeros((b, m), bool), object_color=np.full((b, m, 3), 0.3, np.float32),
               object_center=np.full((b, m, 3), 0.7, np.float32), object_num_points=np.full((b, m), 99.0, np.float32))
    for i, c in enumerate(cells):
        n = len(c["num"])
        out["xyz"][i, :n], out["rgb"][i, :n] = c["xyz"], c["rgb"]
        out["object_color"][i, :n], out["object_center"][i, :n] = c["color"], c["center"]
        out["object_num_points"][i, :n], out["object_mask"][i, :n] = c["num"], True
    out = {k: jnp.asarray(v) for k, v in out.items()}
    out["hint_t5"] = jnp.asarray(t5.reshape(b, 6, t5.shape[1], W))
    # The reference has no padding mask (pad tokens take part); with reference_quirks ours ignores it.
    out["hint_t5_mask"] = jnp.asarray(np.arange(t5.shape[1]) < np.random.default_rng(0).integers(
        2, t5.shape[1] + 1, (b, 6, 1)))
    out["valid"] = jnp.ones((b,), bool)
    return out


def torch_cells(cells):
    return [{k: torch.tensor(v) for k, v in c.items()} for c in cells]


def run(model, method, batch):
    graphdef, state = nnx.split(model)
    return jax.jit(lambda s, b: getattr(nnx.merge(graphdef, s), method)(b))(state, batch)


# ----------------------------------------------------------------------------- tests


def test_text2loc_coarse_matches_torch_reference():
    torch.manual_seed(0)
    ref = randomize(Coarse(D), 1)
    cfg, model = jax_model("coarse")
    load(model, cfg, "coarse", ref)
    cells = cells_data([4, 2, 5], seed=2)
    t5 = np.random.default_rng(3).normal(size=(3 * 6, 7, W)).astype(np.float32)
    batch = batch_from(cells, 6, t5)
    with torch.no_grad():
        want_text = ref.encode_text(torch.tensor(t5), 3).numpy()
        want_cells = ref.encode_objects(torch_cells(cells)).numpy()
    np.testing.assert_allclose(run(model, "encode_text", batch), want_text, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(run(model, "encode_cells", batch), want_cells, rtol=1e-4, atol=1e-4)


def test_text2loc_fine_matches_torch_reference():
    torch.manual_seed(4)
    ref = randomize(Fine(D), 5)
    cfg, model = jax_model("fine")
    load(model, cfg, "fine", ref)
    cells = cells_data([5, 5, 5], seed=6)  # the reference pads every cell to the same count
    t5 = np.random.default_rng(7).normal(size=(3 * 6, 6, W)).astype(np.float32)
    batch = batch_from(cells, 5, t5)
    batch["object_mask"] = batch["object_mask"].at[:, 4].set(False)  # quirks: still an object ("pad")
    with torch.no_grad():
        want = ref(torch_cells(cells), torch.tensor(t5)).numpy()
    np.testing.assert_allclose(run(model, "__call__", batch), want, rtol=1e-4, atol=1e-4)
