"""The score-based anchor planner (METHOD.md §2), one file read top to bottom.

1. per-modality encoders turn the ego history, agents, lane pieces and static objects into
   one token each (PointNet-style: a point MLP, then a masked max over points / frames);
2. a transformer encoder mixes the scene tokens;
3. every anchor is embedded once per forward (Fourier features of its poses → MLP): the
   embedding does not depend on the scene;
4. decoder layers: anchor queries cross-attend to the scene tokens (no self-attention among
   anchors, so cost is linear in K), then an MLP;
5. one logit per anchor; π(a_i | s) = softmax(z)_i, executed as the argmax.
"""

from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from r2lpl.model import anchors as anchors_lib
from r2lpl.model import features as features_lib

POS_SCALE_M = 50.0  # [m] positions are divided by this before the encoders (order of the radii)
SPEED_SCALE_MPS = 10.0  # [m/s] velocities and speed limits likewise
SIZE_SCALE_M = 5.0  # [m] box sizes
ANCHOR_POS_SCALE_M = 64.0  # [m] anchor x, y before the Fourier features (4 s at 16 m/s)
NUM_MODALITIES = 4  # ego, agent, lane, static: a learned embedding tells the tokens apart
# Anchor-query rows (B x K) per decoder pass without autograd: the (rows, mlp_ratio D) MLP
# activations of 8192 rows stay in cache (cpu preset, 64 scenes x 1024 anchors, one core:
# 230 -> 175 ms thread CPU against one 65536-row pass; bench/planner.py)
INFERENCE_QUERY_ROWS = 8192


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Model size and the features it reads; stored in every checkpoint."""

    num_anchors: int = anchors_lib.PRESET_K["cpu"]
    hidden: int = 32  # D, token and query width
    heads: int = 2
    encoder_depth: int = 2
    decoder_depth: int = 1
    mlp_ratio: int = 2  # MLP hidden = mlp_ratio * D
    fourier_bands: int = 4  # anchor Fourier frequencies 2^0 … 2^(bands-1) per pose value
    dropout: float = 0.0
    bias: bool = True  # biases in Linear and LayerNorm (nanoGPT's switch: off is faster on CPU,
    # where a Linear's bias costs a full extra pass over the (B, K, D) activations)
    query_chunk: int = 65536  # anchor-query rows (B x K) per decoder pass: bounds activation memory
    # The ego token's inputs (issue 17, PlanTF's finding): with ego_history False it sees only the
    # current frame (pose, velocity) and the dynamics, not the 2 s of its own past, which a planner
    # otherwise extrapolates instead of reading the scene (the copycat shortcut). In training, each
    # sample's kinematic state (velocity of every ego frame, speed, acceleration, steering) is
    # zeroed with probability ego_state_dropout, so the pose and the scene must carry the decision.
    ego_history: bool = True
    ego_state_dropout: float = 0.0
    features: features_lib.FeatureConfig = features_lib.FeatureConfig()

    def __post_init__(self) -> None:
        if self.hidden % self.heads:
            raise ValueError(f"PlannerConfig: hidden {self.hidden} is not divisible by heads {self.heads}")
        if not 0.0 <= self.ego_state_dropout <= 1.0:
            raise ValueError(f"PlannerConfig: ego_state_dropout must lie in [0, 1], got {self.ego_state_dropout}")

    @staticmethod
    def preset(name: str) -> "PlannerConfig":
        """tiny (tests), cpu (default; bench/planner.py gives its cost per batch of 64 scenes), paper."""
        if name not in PRESETS:
            raise ValueError(f"unknown planner preset {name!r}: choose one of {', '.join(PRESETS)}")
        return PRESETS[name]

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "PlannerConfig":
        d = dict(d)
        feats = features_lib.FeatureConfig(**d.pop("features"))
        return PlannerConfig(**d, features=feats)


PRESETS = {
    "tiny": PlannerConfig(
        num_anchors=anchors_lib.PRESET_K["tiny"], hidden=32, heads=2, encoder_depth=1, decoder_depth=1,
        mlp_ratio=2, fourier_bands=2,
        features=features_lib.FeatureConfig(max_agents=8, max_lanes=16, points_per_lane=8, max_static=4)),
    # Cost (bench/planner.py, 64 scenes x 1024 anchors, one core): hidden 32 ~87 ms, hidden 64
    # ~350 ms (280 ms thread CPU); the per-query work on the (B, K, D) activations
    # (cross-attention over ~53 tokens, the MLP, two LayerNorms) dominates.
    # The base recipe (issue 17, README "A base that reads the scene"): no ego history and state
    # dropout 0.75 lifted the cpu base from 43.9 to 63.3 NR on synth-random (constant velocity
    # 43.9); with the perturbed samples of model.train.PRESET_PERTURB, 64.1 (synth-hard 60.4);
    # hidden 64 with 4 heads (250 k parameters, 12 epochs), 73.3 (synth-hard 68.1).
    "cpu": PlannerConfig(
        hidden=64, heads=4, bias=False, ego_history=False, ego_state_dropout=0.75,
        features=features_lib.FeatureConfig(max_agents=16, max_lanes=32, points_per_lane=10, max_static=4)),
    # the paper's code: hidden 256, depths 4 / 8, PyTorch's default feed-forward width 2048 (8 D)
    "paper": PlannerConfig(
        num_anchors=anchors_lib.PRESET_K["paper"], hidden=256, heads=8, encoder_depth=4, decoder_depth=8,
        mlp_ratio=8, fourier_bands=6, query_chunk=16384, ego_history=False, ego_state_dropout=0.75,
        features=features_lib.FeatureConfig(max_agents=32, max_lanes=64, points_per_lane=20, max_static=8)),
}


# --------------------------------------------------------------------------- building blocks

class MLP(nn.Module):
    def __init__(self, d_in: int, d_hidden: int, d_out: int, dropout: float = 0.0, bias: bool = True):
        super().__init__()
        self.fc = nn.Linear(d_in, d_hidden, bias=bias)
        self.proj = nn.Linear(d_hidden, d_out, bias=bias)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dropout(self.proj(F.gelu(self.fc(x))))

    def residual(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """x + MLP(h), the residual added inside the output matmul (one pass fewer over x)."""
        if self.proj.bias is not None or (self.training and self.dropout.p > 0.0):
            return x + self(h)
        g = F.gelu(self.fc(h))
        return torch.addmm(x.reshape(-1, x.shape[-1]), g.reshape(-1, g.shape[-1]), self.proj.weight.t()).view(x.shape)


def masked_max(x: torch.Tensor, mask: torch.Tensor, dim: int, in_place: bool = False) -> torch.Tensor:
    """Max over ``dim`` of the entries where mask is True; 0 where none is (padded rows).
    ``in_place``: x's masked entries are overwritten (one copy of x fewer)."""
    neg = torch.finfo(x.dtype).min
    out = (x.masked_fill_ if in_place else x.masked_fill)(~mask.unsqueeze(-1), neg).amax(dim)
    return out.masked_fill(~mask.any(dim).unsqueeze(-1), 0.0)


class PointNet(nn.Module):
    """Point MLP → masked max over the point axis → MLP with per-set attributes → one token."""

    def __init__(self, d_point: int, d_attr: int, cfg: PlannerConfig):
        super().__init__()
        d = cfg.hidden
        self.point = MLP(d_point, d, d, bias=cfg.bias)
        self.out = MLP(d + d_attr, d * cfg.mlp_ratio, d, bias=cfg.bias)

    def forward(self, points: torch.Tensor, mask: torch.Tensor, attrs: torch.Tensor) -> torch.Tensor:
        # points (B, S, P, F), mask (B, S, P), attrs (B, S, A)
        # without autograd the fresh point activations are masked in place
        h = masked_max(self.point(points), mask, dim=2, in_place=not torch.is_grad_enabled())  # (B, S, D)
        return self.out(torch.cat([h, attrs], -1))  # (B, S, D)


class SelfAttentionBlock(nn.Module):
    """Pre-LN transformer block over the scene tokens (nanoGPT Block, with a key mask)."""

    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        d = cfg.hidden
        self.heads = cfg.heads
        self.ln_1 = nn.LayerNorm(d, bias=cfg.bias)
        self.qkv = nn.Linear(d, 3 * d, bias=cfg.bias)
        self.proj = nn.Linear(d, d, bias=cfg.bias)
        self.ln_2 = nn.LayerNorm(d, bias=cfg.bias)
        self.mlp = MLP(d, cfg.mlp_ratio * d, d, cfg.dropout, cfg.bias)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(self.ln_1(x)).split(d, dim=2)
        q, k, v = (t.view(b, n, self.heads, d // self.heads).transpose(1, 2) for t in (q, k, v))  # (B, h, N, hd)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=key_mask[:, None, None, :])
        x = x + self.proj(y.transpose(1, 2).reshape(b, n, d))  # (B, N, D)
        return self.mlp.residual(x, self.ln_2(x))


class CrossAttentionBlock(nn.Module):
    """Anchor queries attend to the scene tokens, then an MLP; no attention among anchors.

    Queries may be shared by the whole batch ((K, D): the first layer, where they are the
    anchor embeddings) or per scene ((B, K, D)); broadcasting keeps the shared projection once.
    """

    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        d = cfg.hidden
        self.heads = cfg.heads
        self.ln_q = nn.LayerNorm(d, bias=cfg.bias)
        self.q = nn.Linear(d, d, bias=cfg.bias)
        self.proj = nn.Linear(d, d, bias=cfg.bias)
        self.ln_2 = nn.LayerNorm(d, bias=cfg.bias)
        self.mlp = MLP(d, cfg.mlp_ratio * d, d, cfg.dropout, cfg.bias)
        self.kv = nn.Linear(d, 2 * d, bias=cfg.bias)

    def scene_kv(self, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values (B, h, N, hd) of the (already normalised) scene tokens (B, N, D)."""
        b, n, d = memory.shape
        k, v = self.kv(memory).split(d, dim=2)
        return tuple(t.view(b, n, self.heads, d // self.heads).transpose(1, 2) for t in (k, v))

    def forward(self, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
        # x (K, D) shared or (B, K, D); k, v (B, h, N, hd); key_mask (B, 1, 1, N) True = attend
        b, d, hd = k.shape[0], x.shape[-1], x.shape[-1] // self.heads
        q = self.q(self.ln_q(x))
        q = q.view(*q.shape[:-1], self.heads, hd).transpose(-3, -2)  # (h, K, hd) or (B, h, K, hd)
        q = q.expand(b, *q.shape[-3:])  # (B, h, K, hd): a view, the shared projection stays one
        # the fused kernel: a separate softmax over (B, h, K, N) scores costs more than all matmuls
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=key_mask)  # (B, h, K, hd)
        y = y.transpose(1, 2).reshape(b, q.shape[2], d)  # (B, K, D)
        x = self.proj(y).add_(x)  # (B, K, D), a shared x broadcasts here
        return self.mlp.residual(x, self.ln_2(x))


def fourier_features(x: torch.Tensor, bands: int) -> torch.Tensor:
    """[x, sin(2^j π x), cos(2^j π x)] for j < bands, on the last axis: (..., F) → (..., F (1 + 2 bands))."""
    freqs = (2.0 ** torch.arange(bands, dtype=x.dtype, device=x.device)) * math.pi
    xf = x.unsqueeze(-1) * freqs  # (..., F, bands)
    return torch.cat([x, xf.sin().flatten(-2), xf.cos().flatten(-2)], -1)


# --------------------------------------------------------------------------- the planner

class AnchorPlanner(nn.Module):
    """Scene encoder + anchor scorer; forward(feats, candidates) → logits (B, K) or (B, C)."""

    def __init__(self, cfg: PlannerConfig, anchor_poses: torch.Tensor):
        super().__init__()
        anchor_poses = torch.as_tensor(anchor_poses, dtype=torch.float32)
        if tuple(anchor_poses.shape) != (cfg.num_anchors, anchors_lib.ANCHOR_STEPS, 3):
            raise ValueError(f"anchor poses {tuple(anchor_poses.shape)} do not match the config's "
                             f"{cfg.num_anchors} anchors x {anchors_lib.ANCHOR_STEPS} poses x 3")
        self.cfg = cfg
        d, fc = cfg.hidden, cfg.features
        t = fc.history_frames
        self.register_buffer("anchor_poses", anchor_poses.clone())  # (K, 20, 3) ego frame
        # frame time [s / 2 s] of each history frame, oldest first: lets the max-pool tell frames apart
        frame_t = -(torch.arange(t - 1, -1, -1, dtype=torch.float32) * fc.history_stride_steps * features_lib.HISTORY_STEP_S) / 2.0
        self.register_buffer("frame_time", frame_t, persistent=False)  # (T,)
        point_t = torch.linspace(0.0, 1.0, fc.points_per_lane)
        self.register_buffer("point_pos", point_t, persistent=False)  # (P,) position along a piece

        # 1. per-modality encoders
        motion_in = features_lib.MOTION_DIM + 1
        self.ego_enc = PointNet(motion_in, features_lib.EGO_DYNAMICS_DIM, cfg)
        self.agent_enc = PointNet(motion_in, 2, cfg)
        self.agent_type = nn.Embedding(len(features_lib.AGENT_TYPES), d)
        self.lane_enc = PointNet(features_lib.LANE_POINT_DIM + 1, 4, cfg)
        self.lane_light = nn.Embedding(features_lib.NUM_LIGHT_STATES, d)
        self.static_enc = MLP(features_lib.STATIC_DIM + 2, cfg.mlp_ratio * d, d, bias=cfg.bias)
        self.static_type = nn.Embedding(len(features_lib.STATIC_TYPES), d)
        self.modality = nn.Embedding(NUM_MODALITIES, d)
        # 2. scene encoder
        self.encoder = nn.ModuleList([SelfAttentionBlock(cfg) for _ in range(cfg.encoder_depth)])
        self.ln_memory = nn.LayerNorm(d, bias=cfg.bias)
        # 3. anchor embedding
        anchor_in = anchors_lib.ANCHOR_STEPS * 3 * (1 + 2 * cfg.fourier_bands)
        self.anchor_mlp = MLP(anchor_in, cfg.mlp_ratio * d, d, bias=cfg.bias)
        # 4. decoder, 5. logit head
        self.decoder = nn.ModuleList([CrossAttentionBlock(cfg) for _ in range(cfg.decoder_depth)])
        self.ln_f = nn.LayerNorm(d, bias=cfg.bias)
        self.head = nn.Linear(d, 1)
        self.apply(self._init_weights)
        self._anchor_cache: tuple | None = None  # (key, (K, D) embeddings) for inference

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        # Linear layers keep PyTorch's default (fan-in) init: nanoGPT's std 0.02 everywhere
        # shrank the scene signal through the encoders' non-residual MLPs until every sample's
        # ego token looked alike (std 0.02 across samples), and a tiny planner learnt a fixed
        # preference over anchors (20-40 % top-1 on 25 samples after 200 steps; 100 % with this)
        if isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, mean=0.0, std=0.02)

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # -- 1. + 2. scene tokens -------------------------------------------------------------
    def _motion_points(self, motion: torch.Tensor) -> torch.Tensor:
        """(..., T, 6) physical → scaled, with the frame time appended: (..., T, 7)."""
        scale = motion.new_tensor([POS_SCALE_M, POS_SCALE_M, 1.0, 1.0, SPEED_SCALE_MPS, SPEED_SCALE_MPS])
        t = self.frame_time.expand(*motion.shape[:-1]).unsqueeze(-1)
        return torch.cat([motion / scale, t], -1)

    def ego_inputs(self, f: features_lib.SceneFeatures) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The ego token's inputs: motion (B, T, 6), its mask (B, T) and dynamics (B, 3), after
        `ego_history` (only the current frame kept) and, in training, `ego_state_dropout`."""
        motion, mask, dyn = f.ego_history, f.ego_history_mask, f.ego_dynamics
        if not self.cfg.ego_history:
            now = torch.zeros_like(mask)
            now[:, -1] = True
            mask = mask & now
        p = self.cfg.ego_state_dropout
        if self.training and p > 0.0:
            drop = torch.rand(motion.shape[0], device=motion.device) < p  # (B,) per sample
            kinematic = motion.new_tensor([0.0, 0.0, 0.0, 0.0, 1.0, 1.0]).bool()  # vx, vy of each frame
            motion = motion.masked_fill(drop[:, None, None] & kinematic, 0.0)
            dyn = dyn.masked_fill(drop[:, None], 0.0)
        return motion, mask, dyn

    def encode_scene(self, f: features_lib.SceneFeatures) -> tuple[torch.Tensor, torch.Tensor]:
        """Scene tokens (B, N, D) after the encoder and their validity (B, N).

        Without autograd the point encoders skip the slots empty in every scene (`occupied_slots`)
        and the encoder reads only the valid tokens (`valid_tokens_first`: N is then the batch's
        largest valid count): an invalid token is masked as a key everywhere, so no valid token
        and no logit depends on it."""
        inference = not torch.is_grad_enabled()
        x, valid = self.scene_tokens(occupied_slots(f) if inference else f)
        if inference:
            x, valid = valid_tokens_first(x, valid)
        for block in self.encoder:
            x = block(x, valid)
        return self.ln_memory(x), valid

    def scene_tokens(self, f: features_lib.SceneFeatures) -> tuple[torch.Tensor, torch.Tensor]:
        """The per-modality tokens (B, N, D) before the encoder and their validity (B, N)."""
        motion, mask, dyn = self.ego_inputs(f)
        dyn = dyn / dyn.new_tensor([SPEED_SCALE_MPS, SPEED_SCALE_MPS, 1.0])
        ego = self.ego_enc(self._motion_points(motion)[:, None], mask[:, None], dyn[:, None])  # (B, 1, D)
        agents = self.agent_enc(self._motion_points(f.agents), f.agents_mask, f.agent_size / SIZE_SCALE_M)
        agents = agents + self.agent_type(f.agent_type)  # (B, A, D)
        lane_pts = torch.cat([f.lanes / f.lanes.new_tensor([POS_SCALE_M, POS_SCALE_M, 1.0, 1.0]),
                              self.point_pos.expand(*f.lanes.shape[:-1]).unsqueeze(-1)], -1)
        lane_attr = torch.stack([f.lane_route.float(), f.lane_speed_limit / SPEED_SCALE_MPS,
                                 f.lane_speed_limit_valid.float(), f.lane_connector.float()], -1)
        lane_mask = f.lane_valid[..., None].expand(*f.lanes.shape[:-1])
        lanes = self.lane_enc(lane_pts, lane_mask, lane_attr) + self.lane_light(f.lane_light)  # (B, L, D)
        static_in = torch.cat([f.static / f.static.new_tensor([POS_SCALE_M, POS_SCALE_M, 1.0, 1.0]),
                               f.static_size / SIZE_SCALE_M], -1)
        static = self.static_enc(static_in) + self.static_type(f.static_type)  # (B, S, D)
        parts = [ego, agents, lanes, static]
        x = torch.cat([p + self.modality.weight[i] for i, p in enumerate(parts)], 1)  # (B, N, D)
        valid = torch.cat([torch.ones_like(f.ego_history_mask[:, :1]), f.agent_valid, f.lane_valid,
                           f.static_valid], 1)  # (B, N); the ego token is always there
        return x, valid

    # -- 3. anchors ------------------------------------------------------------------------
    def anchor_embeddings(self) -> torch.Tensor:
        """(K, D) embedding of every anchor: scene-independent, computed once per forward; without
        autograd kept from the last forward while the anchors and the embedding's parameters are
        the same tensors at the same version (an optimiser step or a loaded state bumps it)."""
        if torch.is_grad_enabled():
            return self._embed_anchors()
        tensors = (self.anchor_poses, *self.anchor_mlp.parameters())
        if any(t.is_inference() for t in tensors):  # no version counter to key on
            return self._embed_anchors()
        key = tuple((t.data_ptr(), t._version, t.dtype, t.device) for t in tensors)
        if self._anchor_cache is None or self._anchor_cache[0] != key:
            self._anchor_cache = (key, self._embed_anchors())
        return self._anchor_cache[1]

    def _embed_anchors(self) -> torch.Tensor:
        p = self.anchor_poses / self.anchor_poses.new_tensor([ANCHOR_POS_SCALE_M, ANCHOR_POS_SCALE_M, math.pi])
        return self.anchor_mlp(fourier_features(p.flatten(1), self.cfg.fourier_bands))  # (K, D)

    # -- 4. + 5. decode ---------------------------------------------------------------------
    def _decode(self, queries: torch.Tensor, kv: list, key_mask: torch.Tensor) -> torch.Tensor:
        """Logits (B, Q) for queries (Q, D) shared or (B, Q, D)."""
        x = queries
        for block, (k, v) in zip(self.decoder, kv):
            x = block(x, k, v, key_mask)  # (B, Q, D)
        if x.dim() == 2:  # decoder_depth 0: the queries never met the scene
            x = x.expand(key_mask.shape[0], *x.shape)
        return self.head(self.ln_f(x)).squeeze(-1)  # (B, Q)

    def forward(self, feats: features_lib.SceneFeatures, candidates: torch.Tensor | None = None
                ) -> torch.Tensor:
        """Logits (B, K) over all anchors, or (B, C) for anchor ids ``candidates`` (B, C).

        Without autograd (inference) the scene is only its valid tokens (`encode_scene`) and the
        decoder passes at most INFERENCE_QUERY_ROWS query rows at a time: the same logits up to
        float rounding (tests/model/test_planner.py), sooner.
        """
        memory, valid = self.encode_scene(feats)  # (B, N, D), (B, N)
        b = memory.shape[0]
        rows = self.cfg.query_chunk if torch.is_grad_enabled() else min(self.cfg.query_chunk, INFERENCE_QUERY_ROWS)
        key_mask = valid[:, None, None, :]  # (B, 1, 1, N)
        kv = [block.scene_kv(memory) for block in self.decoder]  # per layer (B, h, N, hd) x 2
        emb = self.anchor_embeddings()  # (K, D)
        if candidates is None:
            queries, n = emb, emb.shape[0]  # shared by the batch
        else:
            queries, n = emb[candidates], candidates.shape[1]  # (B, C, D)
        # Anchors never attend to each other, so query chunks are exact: they only bound memory.
        step = max(1, rows // b)
        if n <= step:
            return self._decode(queries, kv, key_mask)
        chunks = [self._decode(queries[..., i:i + step, :], kv, key_mask) for i in range(0, n, step)]
        return torch.cat(chunks, 1)  # (B, K) or (B, C)


# each modality's slot fields (axis 1 of SceneFeatures), by the field that says a slot is valid
_SLOT_FIELDS = {"agent_valid": ("agents", "agents_mask", "agent_type", "agent_size"),
                "lane_valid": ("lanes", "lane_route", "lane_speed_limit", "lane_speed_limit_valid", "lane_light",
                               "lane_connector"),
                "static_valid": ("static", "static_size", "static_type")}


def occupied_slots(f: features_lib.SceneFeatures) -> features_lib.SceneFeatures:
    """The features with each modality's slots cut after the last one valid in some scene (the
    features fill slots nearest first, so that is the batch's largest count): the slots cut are
    empty in every scene, tokens nothing attends to."""
    cut = {}
    for valid_name, names in _SLOT_FIELDS.items():
        used = getattr(f, valid_name).any(0).nonzero()
        n = int(used.max()) + 1 if len(used) else 0
        cut.update({k: getattr(f, k)[:, :n] for k in (valid_name, *names)})
    return dataclasses.replace(f, **cut)


def valid_tokens_first(memory: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Scene tokens (B, N, D) and validity (B, N) reordered valid first (stable) and cut to the
    largest valid count of the batch. Attention does not depend on the keys' order and a masked key
    weighs exactly 0, so the decoder reads the same scene from fewer keys."""
    order = torch.argsort((~valid).to(torch.uint8), dim=1, stable=True)[:, :int(valid.sum(1).max())]  # (B, N')
    return memory.gather(1, order[..., None].expand(-1, -1, memory.shape[-1])), valid.gather(1, order)
