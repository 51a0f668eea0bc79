"""Paired (blurred, sharp) detection data from jfd3_blur's output, with pair-identical augmentation."""
from .paired import DEIM_POLICY, EpochSampler, PairCollate, PairedDetection, build_dataset, read_image

__all__ = ["DEIM_POLICY", "EpochSampler", "PairCollate", "PairedDetection", "build_dataset", "read_image"]
