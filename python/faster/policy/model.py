"""The policy network: a small pi0.5-shaped VLA whose action expert takes one flow time per token.

Shapes (B batch, H horizon, D action dim, P prefix tokens)::

    encode(images [B, C, S, S, 3] uint8, tokens [B, L] int64, state [B, state_dim]) -> PrefixCache
    velocity(cache, x [B, H, D], tau [B, H]) -> v [B, H, D]

``encode`` is the "VLM" pass (t_VLM), run once per chunk; ``velocity`` is one action-expert
step (t_AE), run once per Euler step. Flow time follows docs/design.md section 1: ``tau = 1``
noise, ``tau = 0`` clean, ``x_tau = tau * eps + (1 - tau) * A``, target velocity ``eps - A``
(eq. 2).

The flow time enters PER TOKEN (the vector tau of Section 3.3): sinusoid(tau_i) -> MLP ->
per-token adaptive RMSNorm scale, shift and gate in every expert layer (adaLN-Zero). A prefix
action (tau_i = 0, Appendix C) is therefore just a token whose time says "clean".

The state is a prefix token (pi0.5) and is also added, through its own projection, to every
action token's input (pi0 puts it in the expert's sequence), so an answer that is a precise
function of the state does not have to reach the expert through attention alone.

In the ``"cached"`` architecture the expert's layer k attends to the keys/values that backbone
layer ``expert_kv_layers[k]`` computed over the prefix (the cache) and to the H action tokens;
the cache is read, never written, so one ``encode`` serves every step. In ``"joint"`` there is no
cache: each step runs the one transformer over prefix and action tokens together (X-VLA-like).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .._extras import requires

with requires("policy", __name__):
    import torch
    import torch.nn.functional as F
    from torch import nn

from .config import PolicyConfig

__all__ = ["PolicyNet", "PrefixCache", "timestep_embedding"]

_EPS = 1e-6
PROMPT_VOCAB = 257  # 0 = padding, 1..256 = UTF-8 byte + 1


def timestep_embedding(tau: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """Sinusoidal embedding of flow times in [0, 1] (pi0's periods), [...] -> [..., dim]."""
    half = dim // 2
    fraction = torch.linspace(0.0, 1.0, half, device=tau.device, dtype=torch.float32)
    period = min_period * (max_period / min_period) ** fraction
    angle = tau.float().unsqueeze(-1) * (2 * math.pi / period)
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)


def _rms(x: torch.Tensor) -> torch.Tensor:
    return F.rms_norm(x, (x.shape[-1],), eps=_EPS)


class Mlp(nn.Module):
    def __init__(self, dim: int, ratio: float):
        super().__init__()
        hidden = max(8, int(dim * ratio))
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.silu(self.fc1(x)))


def _heads(t: torch.Tensor, num_heads: int) -> torch.Tensor:
    b, n, _ = t.shape
    return t.view(b, n, num_heads, -1).transpose(1, 2)


def _merge(t: torch.Tensor) -> torch.Tensor:
    b, h, n, d = t.shape
    return t.transpose(1, 2).reshape(b, n, h * d)


class PrefixBlock(nn.Module):
    """A bidirectional pre-RMSNorm backbone layer that also returns its keys and values.

    ``kv_only``: the last layer the expert reads needs only its key/value projection.
    """

    def __init__(self, cfg: PolicyConfig, kv_only: bool = False):
        super().__init__()
        self.num_heads = cfg.num_heads
        self.kv_only = kv_only
        self.norm1 = nn.RMSNorm(cfg.width, eps=_EPS)
        if kv_only:
            self.kv = nn.Linear(cfg.width, 2 * cfg.attn_dim)
        else:
            self.qkv = nn.Linear(cfg.width, 3 * cfg.attn_dim)
            self.out = nn.Linear(cfg.attn_dim, cfg.width)
            self.norm2 = nn.RMSNorm(cfg.width, eps=_EPS)
            self.mlp = Mlp(cfg.width, cfg.mlp_ratio)

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor]:
        y = self.norm1(h)
        if self.kv_only:
            k, v = self.kv(y).chunk(2, dim=-1)
            return None, _heads(k, self.num_heads), _heads(v, self.num_heads)
        q, k, v = (_heads(t, self.num_heads) for t in self.qkv(y).chunk(3, dim=-1))
        h = h + self.out(_merge(F.scaled_dot_product_attention(q, k, v)))
        h = h + self.mlp(self.norm2(h))
        return h, k, v


class ExpertBlock(nn.Module):
    """An action-expert layer with per-token adaptive RMSNorm (scale, shift, gate per sublayer).

    ``mod`` [B, T, 6 * width] comes from each token's flow-time embedding; with
    ``prefix_kv`` the tokens also attend to those cached keys/values (which are not modified).
    """

    def __init__(self, width: int, cfg: PolicyConfig):
        super().__init__()
        self.num_heads = cfg.num_heads
        self.qkv = nn.Linear(width, 3 * cfg.attn_dim)
        self.out = nn.Linear(cfg.attn_dim, width)
        self.mlp = Mlp(width, cfg.mlp_ratio)

    def forward(
        self, h: torch.Tensor, mod: torch.Tensor, prefix_kv: tuple[torch.Tensor, torch.Tensor] | None = None
    ) -> torch.Tensor:
        s1, b1, g1, s2, b2, g2 = mod.chunk(6, dim=-1)
        y = _rms(h) * (1 + s1) + b1
        q, k, v = (_heads(t, self.num_heads) for t in self.qkv(y).chunk(3, dim=-1))
        if prefix_kv is not None:
            k = torch.cat([prefix_kv[0], k], dim=2)
            v = torch.cat([prefix_kv[1], v], dim=2)
        h = h + g1 * self.out(_merge(F.scaled_dot_product_attention(q, k, v)))
        y = _rms(h) * (1 + s2) + b2
        return h + g2 * self.mlp(y)


@dataclass(frozen=True)
class PrefixCache:
    """What one ``encode`` pass leaves for the expert steps; read-only by contract.

    ``kv``: per expert layer, the cached (keys, values) [B, heads, P, head_dim] ("cached");
    ``tokens``: the embedded prefix tokens [B, P, width] ("joint").
    """

    batch: int
    kv: tuple[tuple[torch.Tensor, torch.Tensor], ...] = ()
    tokens: torch.Tensor | None = None
    state: torch.Tensor | None = None  # the state's embedding for the expert tokens [B, expert_width]

    def row(self, i: int) -> PrefixCache:
        """Row ``i`` of a batched cache, as a cache of batch 1 (views, no copy)."""
        kv = tuple((k[i : i + 1], v[i : i + 1]) for k, v in self.kv)
        tokens = None if self.tokens is None else self.tokens[i : i + 1]
        state = None if self.state is None else self.state[i : i + 1]
        return PrefixCache(batch=1, kv=kv, tokens=tokens, state=state)

    @staticmethod
    def cat(caches: list[PrefixCache]) -> PrefixCache:
        """The caches stacked along the batch (one copy): what a batched expert step of their
        rows reads (continuous batching)."""
        if len(caches) == 1:
            return caches[0]
        first = caches[0]
        kv = tuple(
            (torch.cat([c.kv[n][0] for c in caches]), torch.cat([c.kv[n][1] for c in caches]))
            for n in range(len(first.kv))
        )
        tokens = None if first.tokens is None else torch.cat([c.tokens for c in caches])
        state = None if first.state is None else torch.cat([c.state for c in caches])
        return PrefixCache(batch=sum(c.batch for c in caches), kv=kv, tokens=tokens, state=state)

    def expand(self, batch: int) -> PrefixCache:
        """The same cache broadcast from batch 1 to ``batch`` (views, no copy)."""
        if self.batch == batch:
            return self
        if self.batch != 1:
            raise ValueError(f"cannot expand a cache of batch {self.batch} to {batch}")
        kv = tuple((k.expand(batch, -1, -1, -1), v.expand(batch, -1, -1, -1)) for k, v in self.kv)
        tokens = None if self.tokens is None else self.tokens.expand(batch, -1, -1)
        state = None if self.state is None else self.state.expand(batch, -1)
        return PrefixCache(batch=batch, kv=kv, tokens=tokens, state=state)


class PolicyNet(nn.Module):
    """The VLA: vision stem + instruction + state tokens -> backbone -> action expert."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        # Normalization statistics (saved with the weights; set from the data before training).
        self.register_buffer("state_mean", torch.zeros(cfg.state_dim))
        self.register_buffer("state_std", torch.ones(cfg.state_dim))
        self.register_buffer("action_mean", torch.zeros(cfg.action_dim))
        self.register_buffer("action_std", torch.ones(cfg.action_dim))

        # Vision stem: stride-2 3x3 convolutions, S x S -> (S/2^(k+1))^2 tokens per camera.
        layers: list[nn.Module] = []
        c_in = 3
        for c in cfg.stem_channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.SiLU()]
            c_in = c
        layers.append(nn.Conv2d(c_in, w, 3, stride=2, padding=1))
        self.stem = nn.Sequential(*layers)
        self.image_pos = nn.Parameter(torch.randn(cfg.num_cameras * cfg.tokens_per_camera, w) * 0.02)
        self.prompt_embed = nn.Embedding(PROMPT_VOCAB, w)
        self.prompt_pos = nn.Parameter(torch.randn(cfg.max_prompt_tokens, w) * 0.02)
        self.state_proj = nn.Linear(cfg.state_dim, w)

        ew = cfg.expert_width
        if cfg.architecture == "cached":
            last = max(cfg.expert_kv_layers)
            self.backbone = nn.ModuleList(PrefixBlock(cfg, kv_only=(i == last)) for i in range(last + 1))
        else:
            self.backbone = nn.ModuleList()
            self.null_time = nn.Parameter(torch.zeros(ew))  # the "no flow time" condition of prefix tokens
        depth = cfg.expert_depth
        self.expert = nn.ModuleList(ExpertBlock(ew, cfg) for _ in range(depth))
        self.action_in = nn.Linear(cfg.action_dim, ew)
        self.state_in = nn.Linear(cfg.state_dim, ew)  # pi0-style: the state also enters every action token
        self.action_pos = nn.Parameter(torch.randn(cfg.horizon, ew) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(cfg.time_embed_dim, ew), nn.SiLU(), nn.Linear(ew, ew))
        # One projection gives every layer's (scale, shift, gate) x 2 plus the final norm's (scale, shift).
        self.modulation = nn.Linear(ew, depth * 6 * ew + 2 * ew)
        self.action_out = nn.Linear(ew, cfg.action_dim)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    # ----------------------------------------------------------------------------------- prefix
    def embed_prefix(self, images: torch.Tensor, tokens: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Prefix tokens [B, P, width] from uint8 images, prompt token ids and a normalized state."""
        cfg = self.cfg
        b = images.shape[0]
        x = images.reshape(b * cfg.num_cameras, cfg.image_size, cfg.image_size, 3).permute(0, 3, 1, 2)
        x = x.to(self.action_pos.dtype) * (2.0 / 255.0) - 1.0
        img = self.stem(x).flatten(2).transpose(1, 2).reshape(b, -1, cfg.width) + self.image_pos
        txt = self.prompt_embed(tokens) + self.prompt_pos
        st = self.state_proj(state).unsqueeze(1)
        return torch.cat([img, txt, st], dim=1)

    def encode(self, images: torch.Tensor, tokens: torch.Tensor, state: torch.Tensor) -> PrefixCache:
        """The backbone pass, once per chunk (t_VLM). ``state`` is already normalized."""
        h = self.embed_prefix(images, tokens, state)
        state_embed = self.state_in(state)
        if self.cfg.architecture == "joint":
            return PrefixCache(batch=h.shape[0], tokens=h, state=state_embed)
        wanted = set(self.cfg.expert_kv_layers)
        kv: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        for i, block in enumerate(self.backbone):
            h_next, k, v = block(h)
            if i in wanted:
                kv[i] = (k, v)
            if h_next is not None:
                h = h_next
        return PrefixCache(batch=h.shape[0], kv=tuple(kv[i] for i in self.cfg.expert_kv_layers), state=state_embed)

    # ----------------------------------------------------------------------------------- expert
    def velocity(self, cache: PrefixCache, x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """One action-expert step (t_AE): velocity [B, H, D] at actions x [B, H, D], times tau [B, H]."""
        cfg = self.cfg
        b, h_len, _ = x.shape
        cache = cache.expand(b)
        cond = self.time_mlp(timestep_embedding(tau, cfg.time_embed_dim).to(x.dtype))  # [B, H, ew]
        h = self.action_in(x) + self.action_pos
        if cache.state is not None:
            h = h + cache.state.unsqueeze(1)
        if cfg.architecture == "joint":
            assert cache.tokens is not None
            p = cache.tokens.shape[1]
            h = torch.cat([cache.tokens, h], dim=1)
            cond = torch.cat([self.null_time.expand(b, p, -1), cond], dim=1)
        mods = self.modulation(F.silu(cond))
        ew = cfg.expert_width
        for k, block in enumerate(self.expert):
            mod = mods[..., k * 6 * ew : (k + 1) * 6 * ew]
            h = block(h, mod, cache.kv[k] if cache.kv else None)
        if cfg.architecture == "joint":
            h = h[:, -h_len:]
            mods = mods[:, -h_len:]
        scale, shift = mods[..., -2 * ew :].chunk(2, dim=-1)
        return self.action_out(_rms(h) * (1 + scale) + shift)

    def forward(
        self, images: torch.Tensor, tokens: torch.Tensor, state: torch.Tensor, x: torch.Tensor, tau: torch.Tensor
    ) -> torch.Tensor:
        """Training forward: encode + one velocity evaluation per sample."""
        return self.velocity(self.encode(images, tokens, state), x, tau)

    # ---------------------------------------------------------------------------- normalization
    def set_normalization(self, state_mean, state_std, action_mean, action_std) -> None:
        for name, value in (
            ("state_mean", state_mean),
            ("state_std", state_std),
            ("action_mean", action_mean),
            ("action_std", action_std),
        ):
            buf = getattr(self, name)
            t = torch.as_tensor(value, dtype=buf.dtype).reshape(buf.shape)
            if name.endswith("std"):
                t = t.clamp_min(1e-3)
            buf.copy_(t)

    def normalize_state(self, state: torch.Tensor) -> torch.Tensor:
        return (state - self.state_mean) / self.state_std

    def normalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return (actions - self.action_mean) / self.action_std

    def unnormalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return actions * self.action_std + self.action_mean

    def num_parameters(self) -> dict[str, int]:
        """Parameter counts: the backbone side (stem, embeddings, backbone) and the action expert."""
        expert_prefixes = (
            "expert.",
            "action_in.",
            "state_in.",
            "action_pos",
            "time_mlp.",
            "modulation.",
            "action_out.",
            "null_time",
        )
        counts = {"backbone": 0, "expert": 0}
        for name, p in self.named_parameters():
            counts["expert" if name.startswith(expert_prefixes) else "backbone"] += p.numel()
        counts["total"] = counts["backbone"] + counts["expert"]
        return counts
