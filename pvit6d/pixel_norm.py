"""Pixel normalisations of network inputs: RGB mean and std on [0, 1] pixel values.

Shared by the training samples (pvit6d/data), the checkpoint's preprocessing record and the
pretrained CNN stems (pvit6d/models), so that none of them imports another for a constant.
"""

from __future__ import annotations

# torchvision / MViTv2 ImageNet training.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# TensorFlow's Inception-style inputs in [-1, 1] (EfficientNet-Lite): (x - 0.5) / 0.5.
SIGNED_UNIT_MEAN = (0.5, 0.5, 0.5)
SIGNED_UNIT_STD = (0.5, 0.5, 0.5)
