"""The ROS message type names the package reads and writes, each named once: what
``lookup`` (``msg_adapters.common``), the bag type store and the tests take."""

# builtin_interfaces
T_DURATION = "builtin_interfaces/msg/Duration"
T_TIME = "builtin_interfaces/msg/Time"

# diagnostic_msgs
T_DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
T_DIAGNOSTIC_STATUS = "diagnostic_msgs/msg/DiagnosticStatus"
T_KEY_VALUE = "diagnostic_msgs/msg/KeyValue"

# geometry_msgs
T_POINT = "geometry_msgs/msg/Point"
T_POSE = "geometry_msgs/msg/Pose"
T_POSE_WITH_COVARIANCE = "geometry_msgs/msg/PoseWithCovariance"
T_QUATERNION = "geometry_msgs/msg/Quaternion"
T_TRANSFORM = "geometry_msgs/msg/Transform"
T_TRANSFORM_STAMPED = "geometry_msgs/msg/TransformStamped"
T_TWIST = "geometry_msgs/msg/Twist"
T_TWIST_WITH_COVARIANCE = "geometry_msgs/msg/TwistWithCovariance"
T_VECTOR3 = "geometry_msgs/msg/Vector3"

# nav_msgs
T_MAP_META_DATA = "nav_msgs/msg/MapMetaData"
T_OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
T_ODOMETRY = "nav_msgs/msg/Odometry"

# rosgraph_msgs
T_CLOCK = "rosgraph_msgs/msg/Clock"

# sensor_msgs
T_CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
T_COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
T_IMAGE = "sensor_msgs/msg/Image"
T_POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
T_POINT_FIELD = "sensor_msgs/msg/PointField"
T_ROI = "sensor_msgs/msg/RegionOfInterest"

# std_msgs
T_COLOR = "std_msgs/msg/ColorRGBA"
T_FLOAT64 = "std_msgs/msg/Float64"
T_HEADER = "std_msgs/msg/Header"

# tf2_msgs
T_TF_MESSAGE = "tf2_msgs/msg/TFMessage"

# vision_msgs
T_BOUNDING_BOX3D = "vision_msgs/msg/BoundingBox3D"
T_DETECTION3D = "vision_msgs/msg/Detection3D"
T_DETECTION3D_ARRAY = "vision_msgs/msg/Detection3DArray"
T_OBJECT_HYPOTHESIS = "vision_msgs/msg/ObjectHypothesis"
T_OBJECT_HYPOTHESIS_WITH_POSE = "vision_msgs/msg/ObjectHypothesisWithPose"

# visualization_msgs
T_MARKER = "visualization_msgs/msg/Marker"
T_MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
T_MESH_FILE = "visualization_msgs/msg/MeshFile"
