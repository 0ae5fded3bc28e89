# Output of the affordance model for one object cloud.
std_msgs/Header header
sensor_msgs/PointCloud2 first_heatmap      # x, y, z, intensity in [0, 1]
sensor_msgs/PointCloud2 second_heatmap     # x, y, z, intensity in [0, 1]
geometry_msgs/Point first_keypoint         # pair 0
geometry_msgs/Point second_keypoint
int32 first_index                          # index of first_keypoint in the input cloud
int32 second_index                         # index of second_keypoint in the input cloud
geometry_msgs/Point[] first_keypoints     # every requested pair (num_pairs), pair 0 first
geometry_msgs/Point[] second_keypoints
