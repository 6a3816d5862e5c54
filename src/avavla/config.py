"""Typed configuration of the AVA-VLA model, with named presets.

`small` (the default) trains on a 2-core CPU in minutes; `paper` has the sizes of the paper's
appendix "Network Architectures". Every field documents itself in one line; `__post_init__`
rejects combinations that cannot work, naming the values.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import types
import typing
from dataclasses import dataclass
from pathlib import Path

from avavla.utils.names import lookup

ACTION_HEADS = ("l1", "gaussian", "bins")
VISION_POS = ("none", "learned")
EXIT_RULES = ("gate", "agreement")
READOUTS = ("mean", "flatten")
HISTORY_PARTS = ("action", "latent")
# names of avavla.model.backbones' registries, checked here so a bad config fails before any build
VISION_BACKBONES = ("cnn", "hf-siglip", "hf-dinov2", "hf-siglip-dinov2")
TEXT_BACKBONES = ("builtin", "hf-text")
# Upper bounds far above any sensible model (the paper preset's largest sizes are 224 px, 1024 wide, 32000
# words): a corrupted or hand-edited config.json fails here instead of allocating terabytes or running a
# billion reasoning iterations per control step.
SIZE_LIMITS = {
    "image_size": 4096,
    "state_dim": 4096,
    "action_dim": 4096,
    "chunk_size": 1000,
    "max_steps": 1000,
    "d_model": 65536,
    "latent_dim": 65536,
    "update_dim": 65536,
    "reasoning_width": 65536,
    "gate_hidden": 65536,
    "exit_adapter_hidden": 65536,
    "head_hidden": 65536,
    "critic_hidden": 65536,
    "cnn_channels": 65536,
    "reasoning_layers": 256,
    "reasoning_heads": 1024,
    "head_layers": 256,
    "text_layers": 256,
    "vision_tokens_side": 256,
    "max_text_tokens": 8192,
    "vocab_size": 10_000_000,
    "n_bins": 65536,
}


@dataclass
class AVAConfig:
    """The AVA-VLA model: encoder psi, latent reasoning (pi_phi, f_theta, g_omega), action head and critic."""

    # --- observation / action interface
    # corner2 alone gives no depth: adding the wrist-mounted behindGripper view took MT10 BC from 69%
    # to 85% (push 0 -> 100%, docs/results.md)
    cameras: tuple[str, ...] = ("corner2", "behindGripper")  # camera names; images arrive as observation.images.<cam>
    image_size: int = 64  # square image side the encoder expects (uint8 HxWx3 input)
    state_dim: int = 4  # proprioception size (Meta-World: hand xyz + gripper)
    action_dim: int = 4  # env action size
    chunk_size: int = 8  # actions predicted per control step (action chunk H)
    n_action_steps: int = 4  # actions of a chunk executed before re-planning (select_action queue)
    # ACT's temporal ensembling: re-plan every step and execute the average of every chunk's
    # prediction for this step, weighted exp(-m * i) with i = 0 the oldest
    temporal_ensemble: float = 0.0  # ACT's temporal ensembling weight m in select_action (0: off)
    # Empty by default: the previous expert action explains 93-100% of the next one's variance, so a
    # policy fed it copies itself (issue 8)
    history: tuple[str, ...] = ()  # h_{t-1} parts that enter the encoder: "action", "latent" (none by default)

    # --- multimodal encoder psi
    vision_backbone: str = "cnn"  # backbone registry name: cnn, hf-siglip, hf-dinov2, hf-siglip-dinov2
    vision_path: str | None = None  # local folder of pretrained weights for hf-* backbones
    text_backbone: str = "builtin"  # "builtin" hashing tokenizer + embedding, or "hf-text"
    text_path: str | None = None  # local folder of a transformers text encoder for "hf-text"
    freeze_pretrained: bool = True  # keep pretrained backbone weights frozen (paper freezes the LM)
    d_model: int = 128  # token width of o~ shared by every modality
    cnn_channels: tuple[int, ...] = (32, 64, 64, 128)  # conv widths of the built-in CNN
    vision_tokens_side: int = 4  # the CNN feature map is pooled to side x side tokens per camera
    # spatial-softmax keypoints (Levine et al. 2016) per camera, read from the CNN's second conv block
    # (1/4 resolution): the expected image (x, y) of each of K learned feature channels, embedded and added
    # to that camera's tokens, so sub-token positions (a 1-2 px goal dot) reach the model; 0: off
    keypoints: int = 0
    vision_pos: str = "learned"  # "learned": an embedding per (camera, token position); "none": order-invariant
    readout: str = "flatten"  # pooled o~ for init/head/critic: "flatten" (position-indexed) or "mean"
    # "flatten" only: each token is first projected to this width (one map shared by every position), so the
    # read-out is D x r + n_tokens x r x D parameters, not n_tokens x D x D; 0 flattens the full token width
    readout_token_dim: int = 0
    vocab_size: int = 4096  # hash buckets of the built-in word tokenizer
    max_text_tokens: int = 16  # instruction tokens kept (longer instructions are truncated)
    text_layers: int = 1  # transformer layers of the built-in instruction encoder

    # --- latent reasoning (pi_phi, f_theta, g_omega)
    latent_dim: int = 128  # z width (the GRU hidden size; paper: 1024)
    update_dim: int = 64  # u in R^update_dim (paper: 64)
    reasoning_layers: int = 1  # transformer blocks of pi_phi (paper: 4; 1 keeps an iteration cheap on CPU)
    reasoning_heads: int = 4  # attention heads of pi_phi (paper: 8)
    reasoning_width: int = 128  # pi_phi hidden width (paper: 512)
    log_std_init: float = -1.0  # initial log sigma of pi_phi (std ~0.37)
    log_std_min: float = -5.0  # lower clamp of pi_phi's log sigma, keeps log-probs finite
    log_std_max: float = 1.0  # upper clamp of pi_phi's log sigma
    gate_hidden: int = 128  # exit gate MLP width
    tau: float = 0.55  # exit threshold: stop when g_omega(z) > tau (paper sec. 3.5)
    min_steps: int = 1  # reasoning iterations always run before the gate may exit
    exit_rule: str = "gate"  # "gate": g_omega(z) > tau; "agreement": DeeR-VLA's successive-action agreement
    agreement_eta: float = 0.05  # "agreement": exit when executed actions moved <= this (normalised units)
    max_steps: int = 6  # K_max: iterations when the gate never fires
    train_steps: int = 6  # iterations unrolled in BC / warmup (= max_steps: every exit depth is trained)
    deep_supervision: bool = True  # action loss at every iteration, so any exit depth acts well
    # per-depth correction of the latent an early exit decodes (model/exit_adapter.py; hidden width, 0: none).
    # Identity at max_steps, so the full depth's action never depends on it; Stage 4 adds and trains it
    # (calibrate.distill_adapter) where the early depths lag the full depth
    exit_adapter_hidden: int = 0

    # --- action head pi_psi and critic
    action_head: str = "l1"  # "l1" regression, "gaussian" (PPO), "bins" (paper main text softmax)
    head_hidden: int = 256  # action head MLP width
    head_layers: int = 4  # action head MLP depth (paper: 4, ReLU)
    n_bins: int = 256  # per-dimension bins of the "bins" head
    critic_hidden: int = 256  # critic V(z) MLP width

    # --- runtime
    device: str = "cpu"  # "cpu", "cuda", "cuda:1", ...
    dtype: str = "float32"  # parameter dtype; autocast_bf16 adds bf16 autocast on CUDA
    autocast_bf16: bool = True  # bf16 autocast for inference/training on CUDA (ignored on CPU)
    fused_inference: bool = True  # inference iterations as fused bare ops (model/fused.py); False: nn.Modules
    preset_name: str = "small"  # preset this config was built from (informational)

    def __post_init__(self) -> None:
        _check_field_types(self)  # first: tuple("corner2") would split a string into letters
        self.cameras = tuple(self.cameras)
        self.history = tuple(self.history)
        self.cnn_channels = tuple(self.cnn_channels)
        if not self.cameras:
            raise ValueError("cameras=() is empty; give at least one camera name")
        _check_sizes(self)  # before any arithmetic on them (reasoning_width % reasoning_heads)
        if self.n_action_steps > self.chunk_size:
            raise ValueError(f"n_action_steps={self.n_action_steps} > chunk_size={self.chunk_size}")
        if not 1 <= self.min_steps <= self.max_steps:
            raise ValueError(
                f"need 1 <= min_steps <= max_steps, got min_steps={self.min_steps}, max_steps={self.max_steps}"
            )
        if not 1 <= self.train_steps <= self.max_steps:
            raise ValueError(f"train_steps={self.train_steps} must be in [1, max_steps={self.max_steps}]")
        if self.reasoning_width % self.reasoning_heads:
            raise ValueError(
                f"reasoning_width={self.reasoning_width} is not divisible by reasoning_heads={self.reasoning_heads}"
            )
        if self.action_head not in ACTION_HEADS:
            lookup("action_head", self.action_head, dict.fromkeys(ACTION_HEADS))
        lookup("vision backbone", self.vision_backbone, dict.fromkeys(VISION_BACKBONES))
        lookup("text backbone", self.text_backbone, dict.fromkeys(TEXT_BACKBONES))
        for part in self.history:
            if part not in HISTORY_PARTS:
                lookup("history part", part, dict.fromkeys(HISTORY_PARTS))
        if self.temporal_ensemble < 0:
            raise ValueError(f"temporal_ensemble={self.temporal_ensemble} must be >= 0 (0 turns it off)")
        if self.exit_rule not in EXIT_RULES:
            lookup("exit_rule", self.exit_rule, dict.fromkeys(EXIT_RULES))
        if self.vision_pos not in VISION_POS:
            lookup("vision_pos", self.vision_pos, dict.fromkeys(VISION_POS))
        if self.readout not in READOUTS:
            lookup("readout", self.readout, dict.fromkeys(READOUTS))
        if self.exit_adapter_hidden < 0:
            raise ValueError(
                f"exit_adapter_hidden={self.exit_adapter_hidden} must be >= 0 "
                "(0: early exits decode their latent as is)"
            )
        if self.exit_adapter_hidden and "latent" in self.history:
            raise ValueError(
                f"exit_adapter_hidden={self.exit_adapter_hidden} with history {list(self.history)}: an early exit "
                "hands on its corrected latent, which training never carried; drop 'latent' from history or "
                "set exit_adapter_hidden=0"
            )
        if self.readout_token_dim < 0:
            raise ValueError(f"readout_token_dim={self.readout_token_dim} must be >= 0 (0: flatten the full width)")
        if self.readout_token_dim and self.readout != "flatten":
            raise ValueError(
                f"readout_token_dim={self.readout_token_dim} projects the tokens of the flatten read-out, "
                f"but readout={self.readout!r}; set readout='flatten' or readout_token_dim=0"
            )
        if self.dtype not in ("float32", "bfloat16", "float16"):
            raise ValueError(f"dtype={self.dtype!r}; expected 'float32', 'bfloat16' or 'float16'")
        if self.keypoints < 0:
            raise ValueError(f"keypoints={self.keypoints} must be >= 0 (0 turns the keypoint read-out off)")
        if self.keypoints and (self.vision_backbone != "cnn" or len(self.cnn_channels) < 2):
            raise ValueError(
                f"keypoints={self.keypoints} needs the built-in CNN with at least 2 conv blocks "
                f"(vision_backbone={self.vision_backbone!r}, cnn_channels={list(self.cnn_channels)}); set keypoints=0"
            )
        if self.image_size < 2 ** len(self.cnn_channels):
            raise ValueError(
                f"image_size={self.image_size} is too small for {len(self.cnn_channels)} stride-2 conv layers"
            )

    # --- presets and (de)serialisation
    @classmethod
    def preset(cls, name: str = "small", **overrides) -> typing.Self:
        """A named preset with field overrides: AVAConfig.preset("paper", device="cuda")."""
        base = lookup("preset", name, PRESETS)
        return cls.from_dict({**base, "preset_name": name, **overrides})  # unknown fields: nearest-name error

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> typing.Self:
        if not isinstance(data, dict):
            raise ValueError(f"a model config must be a JSON object of fields; got {type(data).__name__}")
        fields = {f.name for f in dataclasses.fields(cls)}
        if "preset" in data:  # checkpoints written before the field was renamed preset_name
            data = {**{k: v for k, v in data.items() if k != "preset"}, "preset_name": data["preset"]}
        unknown = sorted(set(data) - fields)
        if unknown:
            lookup("config field", unknown[0], dict.fromkeys(fields))
        return cls(**data)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> AVAConfig:
        """A saved config; fields it predates take the value that reproduces the model it was saved with.

        AVAConfig.load reads any policy's config.json: its `policy` field picks the class (CoTConfig).
        """
        data = json.loads(Path(path).read_text())
        if not isinstance(data, dict):
            return cls.from_dict(data)
        if cls is AVAConfig:
            cls = config_class(data)
        return cls.from_dict({**LEGACY_DEFAULTS, **data})

    def with_overrides(self, overrides: dict) -> typing.Self:
        """A copy with fields replaced (validated again)."""
        return type(self).from_dict({**self.to_dict(), **overrides})

    @property
    def n_tokens(self) -> int:
        """Number of tokens in o~: vision per camera, text, state, history."""
        vision = len(self.cameras) * self.vision_tokens_side**2
        return vision + self.max_text_tokens + 1 + (1 if self.history else 0)


def _type_ok(value: object, hint: typing.Any) -> bool:
    """Is value of the annotated type, as JSON gives it? int excludes bool, float accepts int, tuples lists."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(value, a) for a in args)
    if origin is tuple:  # tuple[X, ...]
        return isinstance(value, (list, tuple)) and all(_type_ok(v, args[0]) for v in value)
    if hint is type(None):
        return value is None
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    return isinstance(value, hint)


def _check_sizes(cfg: AVAConfig) -> None:
    positive = (
        "image_size",
        "state_dim",
        "action_dim",
        "chunk_size",
        "n_action_steps",
        "d_model",
        "latent_dim",
        "update_dim",
        "reasoning_layers",
        "reasoning_heads",
        "head_layers",
        "vision_tokens_side",
    )
    for name in positive:
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name}={getattr(cfg, name)} must be >= 1")
    for name, limit in SIZE_LIMITS.items():
        value = getattr(cfg, name)
        if (max(value, default=0) if isinstance(value, tuple) else value) > limit:
            raise ValueError(f"{name}={value} is absurdly large; expected at most {limit}")


@functools.cache
def _field_hints(cls: type) -> dict:
    return typing.get_type_hints(cls)  # the annotations are strings (from __future__ import annotations)


def _check_field_types(cfg: AVAConfig) -> None:
    # a dataclass with eq=True sets its instances' __hash__ to None, which mypy reads as the class's own
    hints = _field_hints(type(cfg))  # type: ignore[arg-type]
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if not _type_ok(value, hints[f.name]):
            expected = f.type + (" (finite)" if "float" in f.type else "")
            raise ValueError(f"config field {f.name!r}: expected {expected}; got {value!r} ({type(value).__name__})")


# Fields added after checkpoints were first written, with the behaviour those checkpoints had.
LEGACY_DEFAULTS: dict[str, object] = {"vision_pos": "none", "readout": "mean", "keypoints": 0}

PRESETS: dict[str, dict] = {
    "small": {},
    # Sizes from the paper's appendix (Network Architectures): pi_phi 4 layers / 8 heads / width 512,
    # U = R^64, GRU width 1024, 768-d visual and language features, 4-layer ReLU action head.
    "paper": dict(
        d_model=768,
        latent_dim=1024,
        update_dim=64,
        reasoning_layers=4,
        reasoning_heads=8,
        reasoning_width=512,
        gate_hidden=512,
        head_hidden=1024,
        head_layers=4,
        critic_hidden=1024,
        image_size=224,
        cnn_channels=(64, 128, 256, 512),
        vision_tokens_side=8,
        max_text_tokens=32,
        text_layers=2,
        vocab_size=32000,
    ),
    # The smallest model that runs the whole code path; for tests.
    "tiny": dict(
        cameras=("corner2",),
        d_model=32,
        latent_dim=32,
        update_dim=8,
        reasoning_layers=1,
        reasoning_heads=2,
        reasoning_width=32,
        gate_hidden=32,
        head_hidden=32,
        head_layers=2,
        critic_hidden=32,
        image_size=32,
        cnn_channels=(8, 16),
        vision_tokens_side=2,
        max_text_tokens=8,
        vocab_size=256,
        chunk_size=4,
        n_action_steps=2,
        max_steps=6,
        train_steps=3,
    ),
}


@dataclass
class CoTConfig(AVAConfig):
    """The explicit chain-of-thought baseline (issue 11): AVA-VLA's encoder psi and action head, with a
    causal text decoder that writes the frame's reasoning before the action instead of the latent loop.
    The latent-loop fields it inherits (reasoning_*, gate, tau, max_steps) are unused."""

    policy: str = "cot"  # the policy this config builds; config.json's dispatch key (AVA-VLA configs lack it)
    decoder_layers: int = 2  # causal transformer blocks (self-attention, cross-attention to o~, MLP)
    decoder_heads: int = 4  # attention heads of each block
    decoder_width: int = 128  # token width of the decoder
    decoder_mlp: int = 512  # hidden width of each block's MLP
    max_reasoning_tokens: int = 48  # generated tokens at most (the templated labels use ~15-20)
    truncate_tokens: int | None = None  # matched-budget variant: stop reasoning after this many tokens (None: off)
    truncate_ms: float | None = None  # ... or once the control step has run this long, encoding included (None: off)
    reasoning_weight: float = 1.0  # weight of the token cross-entropy beside the action loss in training
    vocab: tuple[str, ...] = ()  # reasoning words (ids after the specials); built from label.reasoning when empty

    def __post_init__(self) -> None:
        super().__post_init__()
        self.vocab = tuple(self.vocab)
        if self.policy != "cot":
            raise ValueError(f"policy={self.policy!r}: a CoTConfig builds the 'cot' policy")
        for name in ("decoder_layers", "decoder_heads", "decoder_width", "decoder_mlp", "max_reasoning_tokens"):
            if not 1 <= getattr(self, name) <= COT_SIZE_LIMITS[name]:
                raise ValueError(f"{name}={getattr(self, name)} must be in [1, {COT_SIZE_LIMITS[name]}]")
        if self.decoder_width % self.decoder_heads:
            raise ValueError(
                f"decoder_width={self.decoder_width} is not divisible by decoder_heads={self.decoder_heads}"
            )
        if self.truncate_tokens is not None and self.truncate_tokens < 0:
            raise ValueError(f"truncate_tokens={self.truncate_tokens} must be >= 0 (None: no token budget)")
        if self.truncate_ms is not None and self.truncate_ms <= 0:
            raise ValueError(f"truncate_ms={self.truncate_ms} must be > 0 (None: no time budget)")
        if self.reasoning_weight < 0:
            raise ValueError(f"reasoning_weight={self.reasoning_weight} must be >= 0")
        if "latent" in self.history:  # z_(t-1) is the latent loop's; the decoder carries nothing between steps
            raise ValueError(f"history={self.history} includes 'latent', which only AVA-VLA has; use ['action'] or []")
        self._check_vocab()

    def _check_vocab(self) -> None:
        if len(self.vocab) > COT_SIZE_LIMITS["vocab"]:
            raise ValueError(f"vocab has {len(self.vocab)} words; expected at most {COT_SIZE_LIMITS['vocab']}")
        bad = next((w for w in self.vocab if not w or any(c.isspace() for c in w) or w.startswith("<")), None)
        if bad is not None:
            raise ValueError(f"vocab word {bad!r}: words are non-empty, without spaces, and '<' starts the specials")
        if len(set(self.vocab)) != len(self.vocab):
            raise ValueError("vocab repeats a word; each word needs one id")

    @classmethod
    def preset(cls, name: str = "small", **overrides) -> CoTConfig:
        """AVAConfig's preset `name` (the encoder and head) with the decoder sizes of COT_PRESETS[name]."""
        return super().preset(name, **{**COT_PRESETS.get(name, {}), **overrides})

    @classmethod
    def from_ava(cls, cfg: AVAConfig, **overrides) -> CoTConfig:
        """The CoT baseline on `cfg`'s encoder and action head, decoder sized by cfg's preset."""
        ava = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(AVAConfig)}
        return cls.from_dict({**ava, **COT_PRESETS.get(cfg.preset_name, {}), **overrides})


COT_SIZE_LIMITS = {
    "decoder_layers": 256,
    "decoder_heads": 1024,
    "decoder_width": 65536,
    "decoder_mlp": 262144,
    "max_reasoning_tokens": 8192,
    "vocab": 1_000_000,
}
COT_PRESETS: dict[str, dict] = {
    "small": {},
    "paper": dict(decoder_layers=4, decoder_heads=8, decoder_width=512, decoder_mlp=2048),
    "tiny": dict(decoder_layers=1, decoder_heads=2, decoder_width=32, decoder_mlp=64, max_reasoning_tokens=24),
}
MODEL_CONFIGS: dict[str, type[AVAConfig]] = {"ava": AVAConfig, "cot": CoTConfig}


def policy_name(cfg: AVAConfig) -> str:
    """Which policy a config builds: "ava" (AVA-VLA) or "cot" (the explicit chain-of-thought baseline)."""
    return getattr(cfg, "policy", "ava")


def config_class(data: dict) -> type[AVAConfig]:
    """The config class of a saved model config (a dict of fields), by its `policy` field."""
    return lookup("policy", data.get("policy", "ava"), MODEL_CONFIGS)


def config_for_policy(cfg: AVAConfig, name: str) -> AVAConfig:
    """`cfg` as the config of policy `name`, keeping the encoder and head fields (CoT fields dropped for "ava")."""
    lookup("policy", name, MODEL_CONFIGS)
    if name == policy_name(cfg):
        return cfg
    if name == "cot":
        return CoTConfig.from_ava(cfg)
    return AVAConfig.from_dict({f.name: getattr(cfg, f.name) for f in dataclasses.fields(AVAConfig)})
