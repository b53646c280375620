"""vanav.vision: the visual fiducial front end -- AprilTag 36h11 detection and tag-bundle poses."""

from vanav.vision.detect import Detection, TagDetector, detect_tags

__all__ = ["Detection", "TagDetector", "detect_tags"]
