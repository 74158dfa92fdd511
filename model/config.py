"""Every choice of the model in one place. The paper (Tse et al., CVPR 2022) leaves several
details open; each has a field here, the default is the reading ``model/README.md`` argues for,
and the alternative readings are options."""

from __future__ import annotations

import difflib
from dataclasses import asdict, dataclass, field, fields

EXCHANGES = ("agcn", "gcn", "spiral", "naive", "none")
# The fields that take one of a few words, and the words.
CHOICES = {"exchange": EXCHANGES, "neighbourhood": ("sigmoid", "literal"), "aggregate": ("features", "positions"),
           "message_into": ("current", "encoder"), "global_rotation": ("axis_angle", "6d"),
           "asso_balance": ("gradient", "fixed"), "mano_tips": ("manopth", "ho3d_v2")}


def check_value(value, annotation: str, where: str):
    """``value`` if it fits a dataclass field's annotation ("int", "float | None", "tuple", ...),
    else ValueError naming ``where``, the value and the expected type. bool is not an int here,
    and an int is a float."""
    ok = {"int": lambda v: isinstance(v, int) and not isinstance(v, bool),
          "float": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
          "bool": lambda v: isinstance(v, bool), "str": lambda v: isinstance(v, str),
          "None": lambda v: v is None, "list": lambda v: isinstance(v, (list, tuple)),
          "tuple": lambda v: isinstance(v, (list, tuple)), "dict": lambda v: isinstance(v, dict)}
    kinds = [k.strip() for k in str(annotation).split("|")]
    if any(k in ok and ok[k](value) for k in kinds) or not any(k in ok for k in kinds):
        return value
    names = {"int": "an integer", "float": "a number", "bool": "true or false", "str": "a string", "None": "null",
             "list": "a list", "tuple": "a list", "dict": "a mapping"}
    raise ValueError(f"{where}: {value!r} is not {' or '.join(names[k] for k in kinds if k in names)}")


@dataclass
class ModelConfig:
    image_size: int = 256            # crop side fed to the encoders
    iterations: int = 2              # P: hand <-> object exchanges per forward pass
    use_agcn: bool = True            # False = the plain two-branch baseline (same as exchange: none)
    # The message between branches: "agcn" (the paper's attention-guided graph convolution),
    # "gcn" / "spiral" (the ablation's plain graph and spiral convolutions), "naive" (the naïve
    # collaborative baseline: embeddings exchanged, meshes decoded only at the end), "none".
    exchange: str = "agcn"
    heads: int = 3                   # K attention heads
    node_features: int = 64          # F: W in R^{F x 3} acts on vertex positions
    # Neighbourhood of the threshold-0.5 rule: "sigmoid" (keep j if sigmoid(e_ij) > 0.5, always
    # keep i, softmax over the kept set — the default) or "literal" (keep j if the softmax weight
    # over all vertices exceeds 0.5, plus i; nearly every vertex then keeps only itself).
    neighbourhood: str = "sigmoid"
    threshold: float = 0.5
    # History: "features" aggregates W v_j (F-dim, LayerNorm over F — GAT-standard, default) or
    # "positions" aggregates raw v_j (3-dim, the paper's literal equation).
    aggregate: str = "features"
    spiral_length: int = 9           # vertices per spiral sequence (exchange: spiral)
    # Messages are LayerNorm-bounded (unit variance over the 512 channels) and scaled by a learned
    # per-branch gate: the object's message to the hand starts at exchange_gate_init, the hand's
    # to the object at hand_message_gate_init. bounded_messages: false drops the LayerNorm only
    # (every exchange kind, naive included): the message is the bare FC output, still times the
    # gate — the first implementation's unbounded message with the gate kept (set
    # exchange_gate_init: 1.0 and hand_message_gate_init: null as well for its exact form, r + φ).
    bounded_messages: bool = True
    exchange_gate_init: float = 0.1
    # The gate on the hand's message to the object branch starts here instead (null:
    # exchange_gate_init, which then starts both). Measured (model/README.md): the hand's message
    # at 0.1 from the start doubled the object's Chamfer in the fit of a fixed batch, the object's
    # message to the hand did not slow anything; started at 0, the hand's gate learns from there.
    hand_message_gate_init: float | None = 0.0
    # Per-vertex channels of the history before the FC to 512 (a factorised N·F -> 512 map:
    # 3.2 M weights a branch instead of 25.5 M); null = the full flattened N x F history.
    message_width: int | None = 8
    # Where a message goes: "current" (r^{t+1} = r^t + γφ^t, each iteration building on the last)
    # or "encoder" (every message added to the encoder's r^0).
    message_into: str = "current"
    # A branch's graph convolution reads the mesh the other branch decoded, but its gradient does
    # not flow back into that mesh (true, default): the object loss then cannot bend the hand
    # estimator toward meshes that inform the object rather than fit the hand, nor the reverse.
    # false lets the gradient through (the first implementation; measured to raise the held-out
    # hand error in every seed, model/README.md).
    detach_meshes: bool = True
    # The estimates before the last exchange iteration (the hand before any message, each further
    # hand and object but the final ones) are supervised too, each with this weight times the
    # final estimate's loss terms; 0 supervises only the final meshes. The paper is silent; with
    # only the final meshes supervised the exchange left the held-out hand error above the
    # no-exchange model's (model/README.md): the hand branch's encoder learnt a feature that
    # needs the message, and the message carries the object branch's errors.
    iteration_loss_weight: float = 1.0
    feature_size: int = 512          # size of r: ResNet-18's pooled feature, so 512 is the only value
    mano_hidden: tuple = (1024, 256)
    # How the hand estimator regresses MANO's global rotation: "axis_angle" (3 values, fed to
    # MANO as its global pose — the paper's 3 + 45 + 10) or "6d" (a continuous 6-D rotation
    # applied about the root; axis-angle wraps at π, which regression handles badly).
    global_rotation: str = "axis_angle"
    # AtlasNet template vertices: an icosphere, 10·4^k + 2 vertices at subdivision k (12, 42, 162,
    # 642 = the paper's, 2562); the object graph convolution runs over them
    atlas_points: int = 642
    atlas_scale: float = 0.2         # AtlasNet output x 0.2 m (obman_train: x 200 mm)
    object_classes: int = 8          # O of the associative loss (8 ObMan categories, 20 DexYCB, ...)
    # Associative loss on Φ_i = [φ_hand; φ_obj] scaled to unit length: M = ΦΦᵀ / τ. Raw dot
    # products of 1024-d messages saturate the row softmax (loss stuck, no gradient); unit length
    # with a temperature keeps P informative. asso_scaled divides raw M by sqrt(d) instead
    # (only with asso_temperature: null).
    asso_temperature: float | None = 0.1
    asso_scaled: bool = False
    # How L_asso is weighed: "gradient" (default) sets its weight every step so that its gradient
    # on the messages is asso_share x the reconstruction terms' there (see model/losses.py);
    # "fixed" uses loss_weights["asso"]. 0.5, not 0.1: at 0.1 the term rose over every
    # learnability run (the reconstruction alone shapes the messages); at 0.5 it falls, with the
    # same reconstruction within the seeds' spread (model/README.md).
    asso_balance: str = "gradient"
    asso_share: float = 0.5
    # Weights of the summed loss. The reconstruction terms are mm² (obman_train's units, ~1e2-1e4
    # during training); the associative term lies in [0, B], so it carries a weight that makes its
    # gradient count next to them.
    loss_weights: dict = field(default_factory=lambda: {"hand_verts": 1.0, "hand_joints": 1.0, "object": 1.0,
                                                          "asso": 1000.0})
    mano_tips: str = "manopth"       # fingertip vertex set of the MANO layer ("ho3d_v2" for HO-3D)

    def __post_init__(self):
        if self.feature_size != 512:
            raise ValueError(f"model.feature_size {self.feature_size}: must be 512, the size of ResNet-18's pooled "
                             "feature that both branches start from")
        icosphere_sizes = [10 * 4 ** k + 2 for k in range(6)]
        if self.atlas_points not in icosphere_sizes:
            raise ValueError(f"model.atlas_points {self.atlas_points}: an icosphere has one of "
                             f"{', '.join(map(str, icosphere_sizes))} vertices")

    def atlas_subdivisions(self) -> int:
        return [10 * 4 ** k + 2 for k in range(6)].index(self.atlas_points)

    def exchange_kind(self) -> str:
        if self.exchange not in EXCHANGES:
            raise ValueError(f"model.exchange {self.exchange!r}: expected one of {', '.join(EXCHANGES)}")
        return "none" if not self.use_agcn else self.exchange

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        d = dict(d or {})
        known = {f.name: f for f in fields(cls)}
        for k, v in d.items():
            if k not in known:
                close = difflib.get_close_matches(k, known, n=1)
                raise ValueError(f"model.{k}: unknown model option" + (f" (did you mean {close[0]!r}?)" if close else ""))
            check_value(v, known[k].type, f"model.{k}")
            if k in CHOICES and v not in CHOICES[k]:
                close = difflib.get_close_matches(str(v), CHOICES[k], n=1)
                raise ValueError(f"model.{k} {v!r}: expected one of {', '.join(CHOICES[k])}"
                                 + (f" (did you mean {close[0]!r}?)" if close else ""))
        if "mano_hidden" in d:
            d["mano_hidden"] = tuple(d["mano_hidden"])
        if "loss_weights" in d:
            d["loss_weights"] = {**cls().loss_weights, **d["loss_weights"]}
        return cls(**d)
