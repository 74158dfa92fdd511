"""Every choice of the model in one place (reference model.md §1 and §3). The paper leaves
several details open; each has a field here, the default is the reference's recommended
reading, and the alternative readings are options."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass
class ModelConfig:
    image_size: int = 256            # crop side fed to the encoders
    iterations: int = 2              # P: hand <-> object exchanges per forward pass
    use_agcn: bool = True            # False = the plain two-branch baseline (no exchange)
    heads: int = 3                   # K attention heads
    node_features: int = 64          # F: W in R^{F x 3} acts on vertex positions
    # Neighbourhood of the threshold-0.5 rule: "sigmoid" (keep j if sigmoid(e_ij) > 0.5, always
    # keep i, softmax over the kept set — the recommended reading) or "literal" (keep j if the
    # softmax weight over all vertices exceeds 0.5, plus i).
    neighbourhood: str = "sigmoid"
    threshold: float = 0.5
    # History: "features" aggregates W v_j (F-dim, LayerNorm over F — GAT-standard, default) or
    # "positions" aggregates raw v_j (3-dim, the paper's literal equation).
    aggregate: str = "features"
    feature_size: int = 512          # size of r (ResNet-18 pooled feature)
    mano_hidden: tuple = (1024, 256)
    atlas_points: int = 642          # icosphere subdivision 3: 642 vertices, 1280 faces
    atlas_scale: float = 0.2         # AtlasNet output x 0.2 m (obman_train: x 200 mm)
    object_classes: int = 8          # O of the associative loss (8 ObMan categories, 20 DexYCB, ...)
    asso_scaled: bool = False        # divide M by sqrt(d) before the softmax (stability option)
    loss_weights: dict = field(default_factory=lambda: {"hand_verts": 1.0, "hand_joints": 1.0, "object": 1.0,
                                                          "asso": 1.0})
    mano_tips: str = "manopth"       # fingertip vertex set of the MANO layer

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        d = dict(d or {})
        if "mano_hidden" in d:
            d["mano_hidden"] = tuple(d["mano_hidden"])
        return cls(**d)
