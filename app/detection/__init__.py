"""Live separation detection: the streaming detector, the criterion check, the evaluation."""

from app.detection.criterion import CriterionCheck, compare_with_criterion, criterion_check
from app.detection.detector import Detector, DetectorConfig, StreamingDetector, make_detector
from app.detection.events import DetectorContext, SeparationEvent

__all__ = [
    "CriterionCheck",
    "Detector",
    "DetectorConfig",
    "DetectorContext",
    "SeparationEvent",
    "StreamingDetector",
    "compare_with_criterion",
    "criterion_check",
    "make_detector",
]
