"""vanav.vision: the visual fiducial front end -- AprilTag 36h11 detection, tag-bundle poses
(:mod:`vanav.vision.frontend`) and bundle calibration from images (:mod:`vanav.vision.calibrate`)."""

from vanav.vision.detect import Detection, TagDetector, detect_tags

__all__ = ["Detection", "TagDetector", "detect_tags"]
