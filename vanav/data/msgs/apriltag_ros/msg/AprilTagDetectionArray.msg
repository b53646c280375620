std_msgs/Header header
apriltag_ros/AprilTagDetection[] detections
