"""Visual latent features (method.md section 2): DINOv2 patch tokens compressed to p latents.

- :mod:`~ctl_data.visual.backbone`: the ViT-S/14 backbone from local weights (or random-vit).
- :mod:`~ctl_data.visual.encoder`: the 384 -> p autoencoder / PCA, safetensors + JSON on disk.
- :mod:`~ctl_data.visual.features`: :class:`FeatureExtractor`, what the gridmaps
  product (GridMapper, ctl_data/maps/mapper.py) uses.
- :mod:`~ctl_data.visual.training`: ``ctl-train encoder`` (token sampling from bags, fitting).
"""

from ctl_data.visual.features import FeatureExtractor, bilinear_sample

__all__ = ["FeatureExtractor", "bilinear_sample"]
