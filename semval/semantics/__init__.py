"""Semantic segmentation stage: a class id per pixel of every image, from ONNX or from masks.

Like the other sub-packages, this one exports nothing itself: every job that imports a
module of it runs this file first, and the light ones (provenance, the rule files' checks)
must not load the inference stack for it.
"""
