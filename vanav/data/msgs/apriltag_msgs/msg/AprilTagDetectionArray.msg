std_msgs/Header header
apriltag_msgs/AprilTagDetection[] detections
