"""Segmenters: ``geometric`` (weights-free, the offline default), ``oracle`` (ground-truth masks), and the
learned ``sam`` and ``fastsam``. Each config has ``build()`` returning a ``Segmenter``."""

from __future__ import annotations

from service.pipeline.segmenters.geometric import GeometricConfig, GeometricSegmenter
from service.pipeline.segmenters.oracle import OracleConfig, OracleSegmenter

__all__ = ["GeometricConfig", "GeometricSegmenter", "OracleConfig", "OracleSegmenter"]
