"""GATs: the OnePose 2D-3D matcher. Query keypoint descriptors are matched directly to 3D points, each point
represented by its own descriptor plus a few of its track's 2D descriptors (the leaves of its graph).

Layers: [aggregation, self, cross] x num_stages. Aggregation attends from each 3D point to its leaves
(and itself); self and cross are linear (elu + 1) attention with an MLP merge, as in LoFTR / SuperGlue's
attentional propagation. A final projection, L2 normalisation and a dual-softmax give the confidence matrix;
mutual nearest neighbours above a threshold are the matches.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from onepose.features.matching import first_per_column

WEIGHTS_DIR = Path(__file__).parents[1] / "weights"


@dataclass(frozen=True)
class GATsConfig:
    descriptor_dim: int = 64  # input descriptors (XFeat)
    model_dim: int = 64
    num_heads: int = 4
    num_stages: int = 3
    num_leaves: int = 8  # sampled track descriptors per 3D point
    aggregation: bool = True  # False: mean descriptors + self/cross layers only (the paper's ablation)
    temperature: float = 0.05  # with identity initialisation this already beats Avg + NN on validation F1
    match_threshold: float = 0.2


class LinearAttention(nn.Module):
    """O(N) attention with the elu + 1 feature map (Katharopoulos et al., used by LoFTR and OnePose)."""

    def forward(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        # q (B, N, H, d), k and v (B, S, H, d)
        q, k = F.elu(q) + 1, F.elu(k) + 1
        kv = torch.einsum("bshd,bshv->bhdv", k, v / v.shape[1])
        normaliser = 1 / (torch.einsum("bnhd,bhd->bnh", q, k.sum(1)) + 1e-6)
        return torch.einsum("bnhd,bhdv,bnh->bnhv", q, kv, normaliser) * v.shape[1]


class Propagation(nn.Module):
    """x <- x + MLP([x, attention(x, source)]): one self (source = x) or cross layer."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.q, self.k, self.v = (nn.Linear(dim, dim, bias=False) for _ in range(3))
        self.merge = nn.Linear(dim, dim, bias=False)
        self.attention = LinearAttention()
        self.mlp = nn.Sequential(
            nn.Linear(2 * dim, 2 * dim, bias=False),
            nn.LayerNorm(2 * dim),
            nn.ReLU(),
            nn.Linear(2 * dim, dim, bias=False),
        )
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        b, h = x.shape[0], self.num_heads
        # one matrix product per input instead of three small ones (a CPU runs small products poorly)
        if source is x:
            q, k, v = F.linear(x, torch.cat([self.q.weight, self.k.weight, self.v.weight])).chunk(3, -1)
        else:
            q = self.q(x)
            k, v = F.linear(source, torch.cat([self.k.weight, self.v.weight])).chunk(2, -1)
        q, k, v = (t.unflatten(-1, (h, x.shape[-1] // h)) for t in (q, k, v))
        message = self.norm(self.merge(self.attention(q, k, v).reshape(b, -1, x.shape[-1])))
        return x + self.mlp(torch.cat([x, message], -1))


class Aggregation(nn.Module):
    """Each 3D point attends over itself and its leaves (padded leaves masked out), then a residual MLP.

    Keys and values are linear in the nodes, so the leaves are never projected: a query is taken into the
    leaves' space (k(leaf) . q = leaf . k^T q) and the attention-weighted sum of raw leaves is projected once.
    The same attention as projecting every leaf, at a tenth of the work for 8 leaves."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.q, self.k, self.v = (nn.Linear(dim, dim, bias=False) for _ in range(3))
        self.mlp = nn.Sequential(
            nn.Linear(2 * dim, 2 * dim, bias=False),
            nn.LayerNorm(2 * dim),
            nn.ReLU(),
            nn.Linear(2 * dim, dim, bias=False),
        )

    def forward(self, points: torch.Tensor, leaves: torch.Tensor, leaf_mask: torch.Tensor) -> torch.Tensor:
        # points (B, M, D), leaves (B, M, L, D), leaf_mask (B, M, L) True for real leaves
        b, m, d = points.shape
        h = self.num_heads
        w_k, w_v = self.k.weight.view(h, d // h, d), self.v.weight.view(h, d // h, d)
        q = self.q(points).view(b, m, h, d // h)
        q_in_nodes = torch.einsum("bmhe,hed->bmhd", q, w_k) / (d // h) ** 0.5  # (B, M, H, D)
        own = (q_in_nodes * points[:, :, None]).sum(-1, keepdim=True)  # the point itself: always valid
        scores = torch.einsum("bmhd,bmld->bmhl", q_in_nodes, leaves)
        scores = torch.cat([own, scores.masked_fill(~leaf_mask[:, :, None], float("-inf"))], -1)
        weights = scores.softmax(-1)
        # zero weight, not -inf, is what keeps a padded leaf's values out of the sum
        nodes = weights[..., :1] * points[:, :, None] + torch.einsum(
            "bmhl,bmld->bmhd", weights[..., 1:], leaves
        )
        message = torch.einsum("bmhd,hed->bmhe", nodes, w_v).reshape(b, m, d)
        return points + self.mlp(torch.cat([points, message], -1))


def dual_softmax(similarity: torch.Tensor) -> torch.Tensor:
    """Confidence = softmax over query keypoints x softmax over 3D points, for (..., N, M) similarities.

    One exp against the global maximum serves both softmaxes (torch's softmax over the strided dim -2 alone
    costs more than the rest of the model on a CPU). Exact while the similarity range stays within ~80
    (unit vectors over a temperature >= 0.025); beyond,
    far-off rows or columns underflow to zero confidence."""
    e = (similarity - similarity.amax((-2, -1), keepdim=True)).exp()
    tiny = torch.finfo(e.dtype).tiny
    return e * e / (e.sum(-1, keepdim=True).clamp_min(tiny) * e.sum(-2, keepdim=True).clamp_min(tiny))


class GATs(nn.Module):
    def __init__(self, config: GATsConfig = GATsConfig()):
        super().__init__()
        self.config = config
        c = config
        self.input_2d = nn.Linear(c.descriptor_dim, c.model_dim)
        self.input_3d = nn.Linear(
            c.descriptor_dim, c.model_dim
        )  # points and leaves share the 3D side's input map
        self.stages = nn.ModuleList()
        for _ in range(c.num_stages):
            stage = nn.ModuleDict(
                {
                    "self": Propagation(c.model_dim, c.num_heads),
                    "cross": Propagation(c.model_dim, c.num_heads),
                }
            )
            if c.aggregation:
                stage["aggregation"] = Aggregation(c.model_dim, c.num_heads)
            self.stages.append(stage)
        self.output_2d = nn.Linear(c.model_dim, c.model_dim)
        self.output_3d = nn.Linear(c.model_dim, c.model_dim)
        self.start_as_identity()

    def start_as_identity(self) -> None:
        """Initialise to match with the raw descriptors (Avg + NN through a dual-softmax): identity input and
        output maps, and each residual block's last layer at zero. Training then starts from the baseline
        instead of from random similarities, which a CPU training budget cannot afford to unlearn."""
        for layer in (self.input_2d, self.input_3d, self.output_2d, self.output_3d):
            nn.init.zeros_(layer.bias)
            nn.init.zeros_(layer.weight)
            n = min(layer.weight.shape)
            layer.weight.data[:n, :n] = torch.eye(n)
        for module in self.modules():
            if isinstance(module, (Propagation, Aggregation)):
                nn.init.zeros_(module.mlp[-1].weight)

    def encode_map(
        self, points: torch.Tensor, leaves: torch.Tensor, leaf_mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The query-independent part: projected leaves and the 3D features after the first aggregation and
        self-attention (computed once per bundle at inference)."""
        x3d, leaves = self.input_3d(points), self.input_3d(leaves)
        first = self.stages[0]
        if "aggregation" in first:
            x3d = first["aggregation"](x3d, leaves, leaf_mask)
        return first["self"](x3d, x3d), leaves

    def similarity(
        self,
        query: torch.Tensor,
        points: torch.Tensor,
        leaves: torch.Tensor,
        leaf_mask: torch.Tensor,
        encoded_map: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """query (B, N, Din) keypoint descriptors; points (B, M, Din) mean track descriptors; leaves (B, M, L,
        Din) with leaf_mask (B, M, L); encoded_map: encode_map's output for these points, if already computed.
        Returns the (B, N, M) similarities over the temperature that the dual-softmax takes."""
        x3d, leaves = encoded_map if encoded_map is not None else self.encode_map(points, leaves, leaf_mask)
        x2d = self.input_2d(query)
        for k, stage in enumerate(self.stages):
            if k > 0:  # the first stage's 3D side is in encode_map
                if "aggregation" in stage:
                    x3d = stage["aggregation"](x3d, leaves, leaf_mask)
                x3d = stage["self"](x3d, x3d)
            x2d = stage["self"](x2d, x2d)
            x2d, x3d = stage["cross"](x2d, x3d), stage["cross"](x3d, x2d)
        f2d = F.normalize(self.output_2d(x2d), dim=-1) / self.config.temperature
        f3d = F.normalize(self.output_3d(x3d), dim=-1)
        return torch.einsum("bnd,bmd->bnm", f2d, f3d)

    def forward(
        self,
        query: torch.Tensor,
        points: torch.Tensor,
        leaves: torch.Tensor,
        leaf_mask: torch.Tensor,
        encoded_map: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """The (B, N, M) dual-softmax confidence matrix (the inputs as in `similarity`)."""
        return dual_softmax(self.similarity(query, points, leaves, leaf_mask, encoded_map))


def sample_leaves(
    track_offsets: np.ndarray,
    track_descriptors: np.ndarray,
    num_leaves: int,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(P, L, D) leaf descriptors and (P, L) mask: up to num_leaves track descriptors per point, zero-padded.

    rng None takes evenly spaced track members (deterministic, for inference); else a random subset
    (training)."""
    lengths = np.diff(track_offsets)
    count = np.minimum(lengths, num_leaves)
    slots = np.arange(num_leaves)
    mask = slots[None] < count[:, None]
    if rng is None:
        members = slots[None] * lengths[:, None] // np.maximum(count[:, None], 1)
    else:  # random keys, members past the track's end sorted last
        keys = rng.random((len(lengths), max(int(lengths.max(initial=0)), num_leaves)))
        keys[np.arange(keys.shape[1])[None] >= lengths[:, None]] = 2.0
        members = np.argsort(keys, axis=1)[:, :num_leaves]
    index = track_offsets[:-1, None] + np.where(mask, members, 0)
    leaves = np.zeros((len(lengths), num_leaves, track_descriptors.shape[1]), np.float32)
    leaves[mask] = track_descriptors[index[mask]]
    return leaves, mask


def mutual_matches(confidence: torch.Tensor, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """(K, 2) mutual-argmax index pairs of a (N, M) confidence matrix above threshold,
    and their confidences."""
    if confidence.numel() == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.float32)
    best_point = confidence.argmax(1)
    best_query = confidence.argmax(0)
    rows = torch.arange(confidence.shape[0])
    scores = confidence[rows, best_point]
    keep = (best_query[best_point] == rows) & (scores > threshold)
    return torch.stack([rows[keep], best_point[keep]], 1).numpy(), scores[keep].numpy()


def dual_softmax_matches(similarity: torch.Tensor, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """`mutual_matches(dual_softmax(similarity), threshold)` for one (N, M) similarity matrix, which it
    overwrites: without the confidence matrix, in a third of the passes over N x M values (inference).

    confidence_ij = e_ij^2 / (row_i col_j) with e = exp(similarity - max), so a row's best point maximises
    e_ij / sqrt(col_j) and a column's best keypoint e_ij / sqrt(row_i). numpy's argmax along rows and torch's
    amax down columns are several times faster than torch's argmax on a CPU (as in views.BundleViews)."""
    if similarity.numel() == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.float32)
    e = similarity.sub_(similarity.max()).exp_()
    tiny = torch.finfo(e.dtype).tiny
    row_sums, col_sums = e.sum(1).clamp_min_(tiny), e.sum(0).clamp_min_(tiny)
    by_row = e * col_sums.rsqrt()[None]
    rows = np.arange(e.shape[0])
    best_point = by_row.numpy().argmax(1)
    scores = by_row.numpy()[rows, best_point] ** 2 / row_sums.numpy()
    by_column = e.mul_(row_sums.rsqrt()[:, None]).numpy()
    mutual = by_column[rows, best_point] >= torch.amax(e, 0).numpy()[best_point]
    keep = np.flatnonzero(mutual & (scores > threshold))
    keep = first_per_column(keep, best_point[keep])
    return np.stack([keep, best_point[keep]], 1), scores[keep]


def save_model(model: GATs, path: Path | str, extra: dict | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    metadata = {"config": json.dumps(asdict(model.config)), "info": json.dumps(extra or {})}
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(path), metadata=metadata)
    return path


def load_model(path: Path | str) -> GATs:
    """Weights from safetensors (no pickle); the architecture comes from the file's metadata."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: GATs weights not found")
    with safe_open(str(path), "pt") as f:
        config = GATsConfig(**json.loads(f.metadata()["config"]))
    model = GATs(config)
    model.load_state_dict(load_file(str(path)))
    return model.eval()
