//! Message definitions embedded in the logs, exactly in the shape ROS ships them.
//!
//! ROS 1 (`ros1msg`): the main type's `.msg` text followed by one section per dependency, each
//! introduced by a line of 80 `=` and a `MSG: pkg/Type` line (what `gendeps --cat` and rosbag
//! write). ROS 2 (`ros2msg`): the same layout with ROS 2 types (`std_msgs/Header` is
//! `builtin_interfaces/Time stamp` + `string frame_id`, no `seq`) and `pkg/msg/Type` schema names.
//! The ROS 1 `md5sum` is computed from the texts with the genmsg algorithm.

use crate::md5::md5_hex;
use std::collections::BTreeMap;

/// The separator line between the sections of a full message definition.
pub const SEPARATOR: &str =
    "================================================================================";

/// One message type: its ROS 1 and ROS 2 names and `.msg` texts.
struct Spec {
    ros1: &'static str,
    ros2: &'static str,
    text1: &'static str,
    text2: &'static str,
}

const HEADER1: &str = "\
# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.
#
# sequence ID: consecutively increasing ID
uint32 seq
#Two-integer timestamp that is expressed as:
# * stamp.sec: seconds (stamp_secs) since epoch (in Python the variable is called 'secs')
# * stamp.nsec: nanoseconds since stamp_secs (in Python the variable is called 'nsecs')
# time-handling sugar is provided by the client library
time stamp
#Frame this data is associated with
string frame_id
";

const HEADER2: &str = "\
# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id
";

const TIME2: &str = "\
# This message communicates ROS Time defined here:
# https://design.ros2.org/articles/clock_and_time.html

# The seconds component, valid over all int32 values.
int32 sec

# The nanoseconds component, valid in the range [0, 1e9).
uint32 nanosec
";

const IMU1: &str = "\
# This is a message to hold data from an IMU (Inertial Measurement Unit)
#
# Accelerations should be in m/s^2 (not in g's), and rotational velocity should be in rad/sec
#
# If the covariance of the measurement is known, it should be filled in (if all you know is the
# variance of each measurement, e.g. from the datasheet, just put those along the diagonal)
# A covariance matrix of all zeros will be interpreted as \"covariance unknown\", and to use the
# data a covariance will have to be assumed or gotten from some other source
#
# If you have no estimate for one of the data elements (e.g. your IMU doesn't produce an orientation
# estimate), please set element 0 of the associated covariance matrix to -1
# If you are interpreting this message, please check for a value of -1 in the first element of each
# covariance matrix, and disregard the associated estimate.

Header header

geometry_msgs/Quaternion orientation
float64[9] orientation_covariance # Row major about x, y, z axes

geometry_msgs/Vector3 angular_velocity
float64[9] angular_velocity_covariance # Row major about x, y, z axes

geometry_msgs/Vector3 linear_acceleration
float64[9] linear_acceleration_covariance # Row major x, y z
";

const IMU2: &str = "\
# This is a message to hold data from an IMU (Inertial Measurement Unit)
#
# Accelerations should be in m/s^2 (not in g's), and rotational velocity should be in rad/sec

std_msgs/Header header

geometry_msgs/Quaternion orientation
float64[9] orientation_covariance # Row major about x, y, z axes

geometry_msgs/Vector3 angular_velocity
float64[9] angular_velocity_covariance # Row major about x, y, z axes

geometry_msgs/Vector3 linear_acceleration
float64[9] linear_acceleration_covariance # Row major x, y z
";

const QUATERNION1: &str = "\
# This represents an orientation in free space in quaternion form.

float64 x
float64 y
float64 z
float64 w
";

const QUATERNION2: &str = "\
# This represents an orientation in free space in quaternion form.

float64 x 0
float64 y 0
float64 z 0
float64 w 1
";

const VECTOR3: &str = "\
# This represents a vector in free space.
# It is only meant to represent a direction. Therefore, it does not
# make sense to apply a translation to it (e.g., when applying a
# generic rigid transformation to a Vector3, tf2 will only apply the
# rotation). If you want your data to be translatable too, use the
# geometry_msgs/Point message instead.

float64 x
float64 y
float64 z
";

const POINT: &str = "\
# This contains the position of a point in free space
float64 x
float64 y
float64 z
";

const POSE: &str = "\
# A representation of pose in free space, composed of position and orientation.
Point position
Quaternion orientation
";

const POSE_WITH_COV: &str = "\
# This represents a pose in free space with uncertainty.

Pose pose

# Row-major representation of the 6x6 covariance matrix
# The orientation parameters use a fixed-axis representation.
# In order, the parameters are:
# (x, y, z, rotation about X axis, rotation about Y axis, rotation about Z axis)
float64[36] covariance
";

const TWIST: &str = "\
# This expresses velocity in free space broken into its linear and angular parts.
Vector3  linear
Vector3  angular
";

const TWIST_WITH_COV: &str = "\
# This expresses velocity in free space with uncertainty.

Twist twist

# Row-major representation of the 6x6 covariance matrix
# The orientation parameters use a fixed-axis representation.
# In order, the parameters are:
# (x, y, z, rotation about X axis, rotation about Y axis, rotation about Z axis)
float64[36] covariance
";

const TWIST_STAMPED1: &str = "\
# A twist with reference coordinate frame and timestamp
Header header
Twist twist
";

const TWIST_STAMPED2: &str = "\
# A twist with reference coordinate frame and timestamp
std_msgs/Header header
Twist twist
";

const ODOMETRY1: &str = "\
# This represents an estimate of a position and velocity in free space.  
# The pose in this message should be specified in the coordinate frame given by header.frame_id.
# The twist in this message should be specified in the coordinate frame given by the child_frame_id
Header header
string child_frame_id
geometry_msgs/PoseWithCovariance pose
geometry_msgs/TwistWithCovariance twist
";

const ODOMETRY2: &str = "\
# This represents an estimate of a position and velocity in free space.
# The pose in this message should be specified in the coordinate frame given by header.frame_id
# The twist in this message should be specified in the coordinate frame given by the child_frame_id

# Includes the frame id of the pose parent.
std_msgs/Header header

# Frame id the pose points to. The twist is in this coordinate frame.
string child_frame_id

# Estimated pose that is typically relative to a fixed world frame.
geometry_msgs/PoseWithCovariance pose

# Estimated linear and angular velocity relative to child_frame_id.
geometry_msgs/TwistWithCovariance twist
";

const IMAGE1: &str = "\
# This message contains an uncompressed image
# (0, 0) is at top-left corner of image
#

Header header        # Header timestamp should be acquisition time of image
                     # Header frame_id should be optical frame of camera
                     # origin of frame should be optical center of camera
                     # +x should point to the right in the image
                     # +y should point down in the image
                     # +z should point into to plane of the image
                     # If the frame_id here and the frame_id of the CameraInfo
                     # message associated with the image conflict
                     # the behavior is undefined

uint32 height         # image height, that is, number of rows
uint32 width          # image width, that is, number of columns

# The legal values for encoding are in file src/image_encodings.cpp
# If you want to standardize a new string format, join
# ros-users@lists.sourceforge.net and send an email proposing a new encoding.

string encoding       # Encoding of pixels -- channel meaning, ordering, size
                      # taken from the list of strings in include/sensor_msgs/image_encodings.h

uint8 is_bigendian    # is this data bigendian?
uint32 step           # Full row length in bytes
uint8[] data          # actual matrix data, size is (step * rows)
";

const IMAGE2: &str = "\
# This message contains an uncompressed image
# (0, 0) is at top-left corner of image

std_msgs/Header header # Header timestamp should be acquisition time of image
                             # Header frame_id should be optical frame of camera

uint32 height                # image height, that is, number of rows
uint32 width                 # image width, that is, number of columns

string encoding       # Encoding of pixels -- channel meaning, ordering, size
                      # taken from the list of strings in include/sensor_msgs/image_encodings.hpp

uint8 is_bigendian    # is this data bigendian?
uint32 step           # Full row length in bytes
uint8[] data          # actual matrix data, size is (step * rows)
";

const COMPRESSED1: &str = "\
# This message contains a compressed image

Header header        # Header timestamp should be acquisition time of image
                     # Header frame_id should be optical frame of camera
                     # origin of frame should be optical center of camera
                     # +x should point to the right in the image
                     # +y should point down in the image
                     # +z should point into to plane of the image

string format        # Specifies the format of the data
                     #   Acceptable values:
                     #     jpeg, png
uint8[] data         # Compressed image buffer
";

const COMPRESSED2: &str = "\
# This message contains a compressed image.

std_msgs/Header header # Header timestamp should be acquisition time of image
                             # Header frame_id should be optical frame of camera

string format                # Specifies the format of the data
                             #   Acceptable values:
                             #     jpeg, png, tiff
uint8[] data                 # Compressed image buffer
";

const RP_CONTROLS1: &str = "Header header\nfloat32 throttle\nfloat32 brake\n";
const RP_CONTROLS2: &str = "std_msgs/Header header\nfloat32 throttle\nfloat32 brake\n";
const RP_FOUR1: &str =
    "Header header\nfloat32 front_left\nfloat32 front_right\nfloat32 rear_left\nfloat32 rear_right\n";
const RP_FOUR2: &str = "std_msgs/Header header\nfloat32 front_left\nfloat32 front_right\nfloat32 rear_left\nfloat32 rear_right\n";

const SPECS: &[Spec] = &[
    Spec {
        ros1: "std_msgs/Header",
        ros2: "std_msgs/msg/Header",
        text1: HEADER1,
        text2: HEADER2,
    },
    Spec {
        ros1: "builtin_interfaces/Time",
        ros2: "builtin_interfaces/msg/Time",
        text1: TIME2,
        text2: TIME2,
    },
    Spec {
        ros1: "sensor_msgs/Imu",
        ros2: "sensor_msgs/msg/Imu",
        text1: IMU1,
        text2: IMU2,
    },
    Spec {
        ros1: "geometry_msgs/Quaternion",
        ros2: "geometry_msgs/msg/Quaternion",
        text1: QUATERNION1,
        text2: QUATERNION2,
    },
    Spec {
        ros1: "geometry_msgs/Vector3",
        ros2: "geometry_msgs/msg/Vector3",
        text1: VECTOR3,
        text2: VECTOR3,
    },
    Spec {
        ros1: "geometry_msgs/Point",
        ros2: "geometry_msgs/msg/Point",
        text1: POINT,
        text2: POINT,
    },
    Spec {
        ros1: "geometry_msgs/Pose",
        ros2: "geometry_msgs/msg/Pose",
        text1: POSE,
        text2: POSE,
    },
    Spec {
        ros1: "geometry_msgs/PoseWithCovariance",
        ros2: "geometry_msgs/msg/PoseWithCovariance",
        text1: POSE_WITH_COV,
        text2: POSE_WITH_COV,
    },
    Spec {
        ros1: "geometry_msgs/Twist",
        ros2: "geometry_msgs/msg/Twist",
        text1: TWIST,
        text2: TWIST,
    },
    Spec {
        ros1: "geometry_msgs/TwistWithCovariance",
        ros2: "geometry_msgs/msg/TwistWithCovariance",
        text1: TWIST_WITH_COV,
        text2: TWIST_WITH_COV,
    },
    Spec {
        ros1: "geometry_msgs/TwistStamped",
        ros2: "geometry_msgs/msg/TwistStamped",
        text1: TWIST_STAMPED1,
        text2: TWIST_STAMPED2,
    },
    Spec {
        ros1: "nav_msgs/Odometry",
        ros2: "nav_msgs/msg/Odometry",
        text1: ODOMETRY1,
        text2: ODOMETRY2,
    },
    Spec {
        ros1: "sensor_msgs/Image",
        ros2: "sensor_msgs/msg/Image",
        text1: IMAGE1,
        text2: IMAGE2,
    },
    Spec {
        ros1: "sensor_msgs/CompressedImage",
        ros2: "sensor_msgs/msg/CompressedImage",
        text1: COMPRESSED1,
        text2: COMPRESSED2,
    },
    Spec {
        ros1: "racepak/rp_controls",
        ros2: "racepak/msg/RpControls",
        text1: RP_CONTROLS1,
        text2: RP_CONTROLS2,
    },
    Spec {
        ros1: "racepak/rp_shock_sensors",
        ros2: "racepak/msg/RpShockSensors",
        text1: RP_FOUR1,
        text2: RP_FOUR2,
    },
    Spec {
        ros1: "racepak/rp_wheel_encoders",
        ros2: "racepak/msg/RpWheelEncoders",
        text1: RP_FOUR1,
        text2: RP_FOUR2,
    },
];

/// ROS built-in field types (ROS 1 and ROS 2 spellings).
const BUILTINS: &[&str] = &[
    "bool", "byte", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64",
    "uint64", "float32", "float64", "string", "wstring", "time", "duration",
];

fn spec_by_ros1(name: &str) -> Option<&'static Spec> {
    SPECS.iter().find(|s| s.ros1 == name)
}

/// One field or constant line of a `.msg` text, comments removed.
struct Line {
    ty: String,
    name: String,
    constant: Option<String>,
}

fn parse_lines(text: &str) -> Vec<Line> {
    let mut out = Vec::new();
    for raw in text.lines() {
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let mut parts = line.split_whitespace();
        let (Some(ty), Some(rest)) = (parts.next(), parts.next()) else {
            continue;
        };
        if let Some((name, value)) = line[ty.len()..].trim().split_once('=') {
            out.push(Line {
                ty: ty.to_string(),
                name: name.trim().to_string(),
                constant: Some(value.trim().to_string()),
            });
        } else {
            out.push(Line {
                ty: ty.to_string(),
                name: rest.to_string(),
                constant: None,
            });
        }
    }
    out
}

/// The base type of a field type (array suffix removed), resolved to a full ROS 1 name;
/// `None` for built-ins.
fn resolve(ty: &str, pkg: &str) -> Option<String> {
    let base = ty.split('[').next().unwrap_or(ty);
    if BUILTINS.contains(&base) {
        return None;
    }
    if base == "Header" {
        return Some("std_msgs/Header".to_string());
    }
    if base.contains('/') {
        // ROS 2 spells `pkg/msg/Type` in places; fold to `pkg/Type`.
        let mut it = base.split('/');
        let first = it.next().unwrap_or("");
        let last = it.next_back().unwrap_or("");
        return Some(format!("{first}/{last}"));
    }
    Some(format!("{pkg}/{base}"))
}

fn package(name: &str) -> &str {
    name.split('/').next().unwrap_or("")
}

/// Dependencies of `ros1_name` in depth-first pre-order, each listed once.
fn dependencies(ros1_name: &str, ros2: bool) -> Vec<&'static Spec> {
    fn visit(name: &str, ros2: bool, seen: &mut Vec<&'static Spec>) {
        let Some(spec) = spec_by_ros1(name) else {
            return;
        };
        let text = if ros2 { spec.text2 } else { spec.text1 };
        for line in parse_lines(text) {
            if line.constant.is_some() {
                continue;
            }
            if let Some(dep) = resolve(&line.ty, package(spec.ros1)) {
                if let Some(d) = spec_by_ros1(&dep) {
                    if !seen.iter().any(|s| s.ros1 == d.ros1) {
                        seen.push(d);
                        visit(d.ros1, ros2, seen);
                    }
                }
            }
        }
    }
    let mut seen = Vec::new();
    visit(ros1_name, ros2, &mut seen);
    seen
}

/// The full ROS 1 message definition (`ros1msg` schema / bag `message_definition`).
pub fn ros1_full_text(ros1_name: &str) -> Option<String> {
    let spec = spec_by_ros1(ros1_name)?;
    let mut out = spec.text1.to_string();
    for dep in dependencies(ros1_name, false) {
        out.push_str(&format!("{SEPARATOR}\nMSG: {}\n{}", dep.ros1, dep.text1));
    }
    Some(out)
}

/// The full ROS 2 message definition (`ros2msg` schema), as rosbag2 writes it.
pub fn ros2_full_text(ros1_name: &str) -> Option<String> {
    let spec = spec_by_ros1(ros1_name)?;
    let mut out = spec.text2.to_string();
    for dep in dependencies(ros1_name, true) {
        out.push_str(&format!("{SEPARATOR}\nMSG: {}\n{}", dep.ros1, dep.text2));
    }
    Some(out)
}

/// The ROS 2 schema name (`pkg/msg/Type`) of a type given by its ROS 1 name.
pub fn ros2_name(ros1_name: &str) -> Option<&'static str> {
    spec_by_ros1(ros1_name).map(|s| s.ros2)
}

/// The ROS 1 `md5sum` of a type (genmsg `compute_md5_text` + MD5).
pub fn ros1_md5(ros1_name: &str) -> Option<String> {
    let mut cache = BTreeMap::new();
    md5_cached(ros1_name, &mut cache)
}

fn md5_cached(name: &str, cache: &mut BTreeMap<String, String>) -> Option<String> {
    if let Some(m) = cache.get(name) {
        return Some(m.clone());
    }
    let spec = spec_by_ros1(name)?;
    let lines = parse_lines(spec.text1);
    let mut buf: Vec<String> = Vec::new();
    for l in lines.iter().filter(|l| l.constant.is_some()) {
        buf.push(format!(
            "{} {}={}",
            l.ty,
            l.name,
            l.constant.as_deref().unwrap_or("")
        ));
    }
    for l in lines.iter().filter(|l| l.constant.is_none()) {
        match resolve(&l.ty, package(spec.ros1)) {
            None => buf.push(format!("{} {}", l.ty, l.name)),
            Some(dep) => {
                let sub = md5_cached(&dep, cache)?;
                buf.push(format!("{sub} {}", l.name));
            }
        }
    }
    let digest = md5_hex(buf.join("\n").as_bytes());
    cache.insert(name.to_string(), digest.clone());
    Some(digest)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn md5sums_match_ros() {
        let known = [
            ("std_msgs/Header", "2176decaecbce78abc3b96ef049fabed"),
            ("sensor_msgs/Imu", "6a62c6daae103f4ff57a132d6f95cec2"),
            ("nav_msgs/Odometry", "cd5e73d190d741a2f92e81eda573aca7"),
            (
                "geometry_msgs/TwistStamped",
                "98d34b0043a2093cf9d9345ab6eef12e",
            ),
            ("sensor_msgs/Image", "060021388200f6f0f447d0fcd9c64743"),
            (
                "sensor_msgs/CompressedImage",
                "8f7a12909da2c9d3332d540a0977563f",
            ),
            // As computed by the Python `rosbags` typestore from the same texts.
            ("racepak/rp_controls", "45e8f133283cdf2c78cc6a9000b580b9"),
            (
                "racepak/rp_shock_sensors",
                "a2c91f746e5d8bec139c834f92ac7468",
            ),
            (
                "racepak/rp_wheel_encoders",
                "a2c91f746e5d8bec139c834f92ac7468",
            ),
        ];
        for (name, md5) in known {
            assert_eq!(ros1_md5(name).unwrap(), md5, "{name}");
        }
    }

    #[test]
    fn full_text_lists_dependencies_once_in_ros_order() {
        let t = ros1_full_text("nav_msgs/Odometry").unwrap();
        let msgs: Vec<&str> = t.lines().filter_map(|l| l.strip_prefix("MSG: ")).collect();
        assert_eq!(
            msgs,
            [
                "std_msgs/Header",
                "geometry_msgs/PoseWithCovariance",
                "geometry_msgs/Pose",
                "geometry_msgs/Point",
                "geometry_msgs/Quaternion",
                "geometry_msgs/TwistWithCovariance",
                "geometry_msgs/Twist",
                "geometry_msgs/Vector3"
            ]
        );
        let t2 = ros2_full_text("sensor_msgs/Imu").unwrap();
        assert!(t2.contains("MSG: builtin_interfaces/Time\n"));
        assert!(!t2.contains("uint32 seq"));
    }
}
