//! Tests for the ROS message definition parser and decoders, against hand-built byte buffers in
//! both wire formats (ROS 1, CDR little- and big-endian) and real definition texts as ROS ships
//! them.

use std::sync::Arc;

use super::*;
use crate::source::{MessageEncoding, SchemaDef};

/// Serializer used to build expected wire bytes by hand, mirroring the alignment rules.
struct Encoder {
    bytes: Vec<u8>,
    cdr: bool,
    big_endian: bool,
}

impl Encoder {
    fn ros1() -> Self {
        Encoder {
            bytes: Vec::new(),
            cdr: false,
            big_endian: false,
        }
    }

    fn cdr(big_endian: bool) -> Self {
        let kind = if big_endian { 0x00 } else { 0x01 };
        Encoder {
            bytes: vec![0x00, kind, 0x00, 0x00],
            cdr: true,
            big_endian,
        }
    }

    fn encoding(&self) -> MessageEncoding {
        if self.cdr {
            MessageEncoding::Cdr
        } else {
            MessageEncoding::Ros1
        }
    }

    fn align(&mut self, n: usize) -> &mut Self {
        if self.cdr {
            let padding = (n - (self.bytes.len() - 4) % n) % n;
            // Padding bytes must be ignored whatever they hold.
            self.bytes.extend(std::iter::repeat_n(0xAA, padding));
        }
        self
    }

    fn put(&mut self, le: &[u8], be: &[u8]) -> &mut Self {
        self.align(le.len());
        self.bytes
            .extend_from_slice(if self.big_endian { be } else { le });
        self
    }

    fn u8(&mut self, v: u8) -> &mut Self {
        self.bytes.push(v);
        self
    }
    fn u16(&mut self, v: u16) -> &mut Self {
        self.put(&v.to_le_bytes(), &v.to_be_bytes())
    }
    fn u32(&mut self, v: u32) -> &mut Self {
        self.put(&v.to_le_bytes(), &v.to_be_bytes())
    }
    fn i32(&mut self, v: i32) -> &mut Self {
        self.put(&v.to_le_bytes(), &v.to_be_bytes())
    }
    fn u64(&mut self, v: u64) -> &mut Self {
        self.put(&v.to_le_bytes(), &v.to_be_bytes())
    }
    fn i64(&mut self, v: i64) -> &mut Self {
        self.put(&v.to_le_bytes(), &v.to_be_bytes())
    }
    fn f32(&mut self, v: f32) -> &mut Self {
        self.put(&v.to_le_bytes(), &v.to_be_bytes())
    }
    fn f64(&mut self, v: f64) -> &mut Self {
        self.put(&v.to_le_bytes(), &v.to_be_bytes())
    }
    fn string(&mut self, s: &str) -> &mut Self {
        if self.cdr {
            self.u32(s.len() as u32 + 1);
            self.bytes.extend_from_slice(s.as_bytes());
            self.bytes.push(0);
        } else {
            self.u32(s.len() as u32);
            self.bytes.extend_from_slice(s.as_bytes());
        }
        self
    }
    /// ROS 1 Header (seq, time, frame_id) or ROS 2 Header (Time, frame_id).
    fn header(&mut self, seq: u32, sec: u32, nsec: u32, frame_id: &str) -> &mut Self {
        if !self.cdr {
            self.u32(seq);
        }
        self.u32(sec).u32(nsec).string(frame_id)
    }
    fn finish(&self) -> Vec<u8> {
        self.bytes.clone()
    }
}

fn schema(name: &str, encoding: &str, text: &str) -> SchemaDef {
    SchemaDef {
        name: name.to_string(),
        encoding: encoding.to_string(),
        text: text.to_string(),
    }
}

fn ros1_layout(name: &str, text: &str) -> Arc<MessageLayout> {
    MessageLayout::parse(&schema(name, "ros1msg", text)).expect("definition compiles")
}

fn ros2_layout(name: &str, text: &str) -> Arc<MessageLayout> {
    MessageLayout::parse(&schema(name, "ros2msg", text)).expect("definition compiles")
}

const SEP: &str =
    "================================================================================";

const ROS1_HEADER: &str = "MSG: std_msgs/Header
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

const QUATERNION: &str = "MSG: geometry_msgs/Quaternion
# This represents an orientation in free space in quaternion form.

float64 x
float64 y
float64 z
float64 w
";

const VECTOR3: &str = "MSG: geometry_msgs/Vector3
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

pub(crate) fn ros1_imu_text() -> String {
    format!(
        "# This is a message to hold data from an IMU (Inertial Measurement Unit)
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

{SEP}
{ROS1_HEADER}
{SEP}
{QUATERNION}
{SEP}
{VECTOR3}"
    )
}

const ROS2_HEADER: &str = "MSG: std_msgs/Header
# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id
";

const ROS2_TIME: &str = "MSG: builtin_interfaces/Time
# This message communicates ROS Time defined here:
# https://design.ros2.org/articles/clock_and_time.html

# The seconds component, valid over all int32 values.
int32 sec

# The nanoseconds component, valid in the range [0, 10e9).
uint32 nanosec
";

fn ros2_imu_text() -> String {
    format!(
        "# This is a message to hold data from an IMU (Inertial Measurement Unit)
#
# Accelerations should be in m/s^2 (not in g's), and rotational velocity should be in rad/sec

std_msgs/Header header # timestamp in the message

geometry_msgs/Quaternion orientation
float64[9] orientation_covariance # Row major about x, y, z axes

geometry_msgs/Vector3 angular_velocity
float64[9] angular_velocity_covariance # Row major about x, y, z axes

geometry_msgs/Vector3 linear_acceleration
float64[9] linear_acceleration_covariance # Row major x, y z

{SEP}
MSG: geometry_msgs/Quaternion
# This represents an orientation in free space in quaternion form.

float64 x 0
float64 y 0
float64 z 0
float64 w 1

{SEP}
MSG: geometry_msgs/Vector3
# This represents a vector in free space.

float64 x
float64 y
float64 z

{SEP}
{ROS2_HEADER}
{SEP}
{ROS2_TIME}"
    )
}

/// Encodes an IMU message whose every float is distinct so misplaced fields show.
fn encode_imu(enc: &mut Encoder, frame_id: &str) -> Vec<u8> {
    enc.header(7, 1_631_300_000, 123_456_789, frame_id);
    for v in [0.1, 0.2, 0.3, 0.9] {
        enc.f64(v);
    }
    for i in 0..9 {
        enc.f64(100.0 + f64::from(i));
    }
    for v in [1.5, -2.5, 3.5] {
        enc.f64(v);
    }
    for i in 0..9 {
        enc.f64(200.0 + f64::from(i));
    }
    for v in [0.01, 0.02, 9.81] {
        enc.f64(v);
    }
    for i in 0..9 {
        enc.f64(300.0 + f64::from(i));
    }
    enc.finish()
}

/// A ROS 1 IMU message for benchmarks.
pub(crate) fn encode_ros1_imu(index: u64) -> Vec<u8> {
    let mut enc = Encoder::ros1();
    encode_imu(&mut enc, "imu_link");
    let mut bytes = enc.finish();
    bytes[..4].copy_from_slice(&(index as u32).to_le_bytes());
    bytes
}

const IMU_PATHS: [&str; 8] = [
    "header.stamp",
    "orientation.w",
    "angular_velocity.x",
    "angular_velocity.z",
    "linear_acceleration.z",
    "linear_acceleration_covariance[8]",
    "header.stamp.sec",
    "header.stamp.nsec",
];

fn check_imu(layout: &Arc<MessageLayout>, bytes: &[u8], encoding: MessageEncoding) {
    let tree = decode(layout, bytes, encoding).expect("decodes");
    assert_eq!(
        tree.get_path("linear_acceleration.z")
            .and_then(Value::as_f64),
        Some(9.81)
    );
    assert_eq!(
        tree.get_path("orientation_covariance[4]")
            .and_then(Value::as_f64),
        Some(104.0)
    );
    assert_eq!(
        tree.get_path("orientation_covariance.4")
            .and_then(Value::as_f64),
        Some(104.0)
    );
    assert_eq!(
        tree.get_path("header.frame_id").and_then(Value::as_str),
        Some("imu_link")
    );
    assert_eq!(
        tree.get_path("header.stamp").and_then(Value::as_time_ns),
        Some(1_631_300_000_123_456_789)
    );
    let extractor = layout.compile_paths(&IMU_PATHS).expect("paths compile");
    let mut out = Vec::new();
    extractor
        .extract(bytes, encoding, &mut out)
        .expect("extracts");
    assert!((out[0] - 1_631_300_000.0 - 0.123_456_789).abs() < 1e-6);
    assert_eq!(
        &out[1..],
        &[0.9, 1.5, 3.5, 9.81, 308.0, 1_631_300_000.0, 123_456_789.0]
    );
    assert_eq!(
        layout.header_stamp_ns(bytes, encoding).expect("stamp"),
        Some(1_631_300_000_123_456_789)
    );
}

#[test]
fn ros1_imu_decodes_from_the_shipped_definition() {
    let layout = ros1_layout("sensor_msgs/Imu", &ros1_imu_text());
    assert!(layout.has_header());
    let mut enc = Encoder::ros1();
    let bytes = encode_imu(&mut enc, "imu_link");
    check_imu(&layout, &bytes, MessageEncoding::Ros1);
    assert_eq!(
        decode(&layout, &bytes, MessageEncoding::Ros1)
            .unwrap()
            .get_path("header.seq"),
        Some(&Value::U64(7))
    );
}

#[test]
fn ros2_imu_decodes_from_cdr_in_both_byte_orders() {
    let layout = ros2_layout("sensor_msgs/msg/Imu", &ros2_imu_text());
    for big_endian in [false, true] {
        // "imu_link" + NUL = 9 bytes, so the first float64 needs 3 padding bytes.
        let mut enc = Encoder::cdr(big_endian);
        let bytes = encode_imu(&mut enc, "imu_link");
        check_imu(&layout, &bytes, MessageEncoding::Cdr);
    }
}

#[test]
fn pl_cdr_encapsulation_headers_decode_as_plain_cdr() {
    let layout = ros2_layout("sensor_msgs/msg/Imu", &ros2_imu_text());
    let mut bytes = encode_imu(&mut Encoder::cdr(false), "imu_link");
    bytes[1] = 0x03;
    check_imu(&layout, &bytes, MessageEncoding::Cdr);
    let mut bytes = encode_imu(&mut Encoder::cdr(true), "imu_link");
    bytes[1] = 0x02;
    check_imu(&layout, &bytes, MessageEncoding::Cdr);
    bytes[1] = 0x07;
    assert!(matches!(
        decode(&layout, &bytes, MessageEncoding::Cdr),
        Err(DecodeError::BadEncapsulation { .. })
    ));
}

fn odometry_text() -> String {
    format!(
        "# This represents an estimate of a position and velocity in free space.  
# The pose in this message should be specified in the coordinate frame given by header.frame_id.
# The twist in this message should be specified in the coordinate frame given by the child_frame_id
Header header
string child_frame_id
geometry_msgs/PoseWithCovariance pose
geometry_msgs/TwistWithCovariance twist

{SEP}
{ROS1_HEADER}
{SEP}
MSG: geometry_msgs/PoseWithCovariance
# This represents a pose in free space with uncertainty.

Pose pose

# Row-major representation of the 6x6 covariance matrix
# The orientation parameters use a fixed-axis representation.
# In order, the parameters are:
# (x, y, z, rotation about X axis, rotation about Y axis, rotation about Z axis)
float64[36] covariance

{SEP}
MSG: geometry_msgs/Pose
# A representation of pose in free space, composed of position and orientation. 
Point position
Quaternion orientation

{SEP}
MSG: geometry_msgs/Point
# This contains the position of a point in free space
float64 x
float64 y
float64 z

{SEP}
{QUATERNION}
{SEP}
MSG: geometry_msgs/TwistWithCovariance
# This expresses velocity in free space with uncertainty.

Twist twist

# Row-major representation of the 6x6 covariance matrix
# The orientation parameters use a fixed-axis representation.
# In order, the parameters are:
# (x, y, z, rotation about X axis, rotation about Y axis, rotation about Z axis)
float64[36] covariance

{SEP}
MSG: geometry_msgs/Twist
# This expresses velocity in free space broken into its linear and angular parts.
Vector3  linear
Vector3  angular

{SEP}
{VECTOR3}"
    )
}

#[test]
fn ros1_odometry_resolves_unqualified_types_in_the_current_package() {
    let layout = ros1_layout("nav_msgs/Odometry", &odometry_text());
    let mut enc = Encoder::ros1();
    enc.header(1, 10, 20, "odom").string("base_link");
    for v in [1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0] {
        enc.f64(v);
    }
    for i in 0..36 {
        enc.f64(f64::from(i));
    }
    for v in [4.0, 5.0, 6.0, 7.0, 8.0, 9.0] {
        enc.f64(v);
    }
    for i in 0..36 {
        enc.f64(-f64::from(i));
    }
    let bytes = enc.finish();
    let extractor = layout
        .compile_paths(&[
            "pose.pose.position.x",
            "pose.pose.position.z",
            "pose.pose.orientation.w",
            "pose.covariance[35]",
            "twist.twist.linear.x",
            "twist.twist.angular.z",
        ])
        .unwrap();
    let mut out = Vec::new();
    extractor
        .extract(&bytes, MessageEncoding::Ros1, &mut out)
        .unwrap();
    assert_eq!(out, vec![1.0, 3.0, 1.0, 35.0, 4.0, 9.0]);
    let tree = decode(&layout, &bytes, MessageEncoding::Ros1).unwrap();
    assert_eq!(
        tree.get_path("child_frame_id").and_then(Value::as_str),
        Some("base_link")
    );
    assert_eq!(
        tree.get_path("twist.covariance[35]")
            .and_then(Value::as_f64),
        Some(-35.0)
    );
    // The whole message was consumed exactly: a truncated copy must fail, not misread.
    assert!(decode(&layout, &bytes[..bytes.len() - 1], MessageEncoding::Ros1).is_err());
}

fn twist_stamped_text() -> String {
    format!(
        "# A twist with reference coordinate frame and timestamp
Header header
Twist twist

{SEP}
{ROS1_HEADER}
{SEP}
MSG: geometry_msgs/Twist
# This expresses velocity in free space broken into its linear and angular parts.
Vector3  linear
Vector3  angular

{SEP}
{VECTOR3}"
    )
}

#[test]
fn twist_stamped_decodes_in_ros1_and_cdr() {
    let ros1 = ros1_layout("geometry_msgs/TwistStamped", &twist_stamped_text());
    let ros2_text = format!(
        "std_msgs/Header header\nTwist twist\n{SEP}\nMSG: geometry_msgs/Twist\nVector3  linear\nVector3  angular\n{SEP}\n\
         MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n{SEP}\n{ROS2_HEADER}{SEP}\n{ROS2_TIME}"
    );
    let ros2 = ros2_layout("geometry_msgs/msg/TwistStamped", &ros2_text);
    for (layout, mut enc) in [
        (ros1, Encoder::ros1()),
        (ros2.clone(), Encoder::cdr(false)),
        (ros2, Encoder::cdr(true)),
    ] {
        enc.header(3, 5, 6, "");
        for v in [0.75, 0.0, 0.0, 0.0, 0.0, -0.5] {
            enc.f64(v);
        }
        let bytes = enc.finish();
        let extractor = layout
            .compile_paths(&["twist.linear.x", "twist.angular.z"])
            .unwrap();
        let mut out = Vec::new();
        extractor.extract(&bytes, enc.encoding(), &mut out).unwrap();
        assert_eq!(out, vec![0.75, -0.5]);
        assert_eq!(
            layout.header_stamp_ns(&bytes, enc.encoding()).unwrap(),
            Some(5_000_000_006)
        );
    }
}

fn image_text() -> String {
    format!(
        "# This message contains an uncompressed image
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

{SEP}
{ROS1_HEADER}"
    )
}

fn compressed_image_text() -> String {
    format!(
        "# This message contains a compressed image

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

{SEP}
{ROS1_HEADER}"
    )
}

#[test]
fn images_expose_their_pixels_without_copying() {
    let layout = ros1_layout("sensor_msgs/Image", &image_text());
    let pixels: Vec<u8> = (0..2 * 3 * 3).map(|i| i as u8).collect();
    let mut enc = Encoder::ros1();
    enc.header(0, 100, 5, "cam")
        .u32(2)
        .u32(3)
        .string("bgr8")
        .u8(0)
        .u32(9)
        .u32(pixels.len() as u32);
    enc.bytes.extend_from_slice(&pixels);
    let bytes = enc.finish();
    let view = image_view(&layout, &bytes, MessageEncoding::Ros1).unwrap();
    assert_eq!(
        (view.height, view.width, view.step),
        (Some(2), Some(3), Some(9))
    );
    assert_eq!(view.encoding, Some("bgr8"));
    assert_eq!(view.data, &pixels[..]);
    assert_eq!(view.stamp_ns, Some(100_000_000_005));
    assert!(std::ptr::eq(
        view.data.as_ptr(),
        bytes[bytes.len() - pixels.len()..].as_ptr()
    ));

    let layout = ros1_layout("sensor_msgs/CompressedImage", &compressed_image_text());
    let jpeg = [0xFF, 0xD8, 0xFF, 0xE0, 1, 2, 3, 0xFF, 0xD9];
    let mut enc = Encoder::ros1();
    enc.header(0, 0, 0, "cam")
        .string("jpeg")
        .u32(jpeg.len() as u32);
    enc.bytes.extend_from_slice(&jpeg);
    let bytes = enc.finish();
    let view = image_view(&layout, &bytes, MessageEncoding::Ros1).unwrap();
    assert_eq!(view.format, Some("jpeg"));
    assert_eq!(view.data, &jpeg[..]);
    assert_eq!(view.stamp_ns, None, "a zero stamp means: use the log time");
    assert_eq!(view.width, None);
}

#[test]
fn ros2_image_in_cdr_aligns_after_the_uint8() {
    let text = format!(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n\
         {SEP}\n{ROS2_HEADER}{SEP}\n{ROS2_TIME}"
    );
    let layout = ros2_layout("sensor_msgs/msg/Image", &text);
    for big_endian in [false, true] {
        let mut enc = Encoder::cdr(big_endian);
        enc.header(0, 1, 2, "c")
            .u32(1)
            .u32(2)
            .string("rgb8")
            .u8(0)
            .u32(6)
            .u32(6);
        enc.bytes.extend_from_slice(&[1, 2, 3, 4, 5, 6]);
        let bytes = enc.finish();
        let view = image_view(&layout, &bytes, MessageEncoding::Cdr).unwrap();
        assert_eq!(
            (view.height, view.width, view.step, view.encoding),
            (Some(1), Some(2), Some(6), Some("rgb8"))
        );
        assert_eq!(view.data, &[1, 2, 3, 4, 5, 6]);
    }
}

#[test]
fn custom_racepak_type_decodes_with_and_without_its_header_section() {
    let body = "Header header\nfloat32 front_left\nfloat32 front_right\nfloat32 rear_left\nfloat32 rear_right";
    let with_section = format!("{body}\n{SEP}\n{ROS1_HEADER}");
    for text in [with_section.as_str(), body] {
        let layout = ros1_layout("racepak/rp_shock_sensors", text);
        let mut enc = Encoder::ros1();
        enc.header(9, 42, 7, "")
            .f32(1.5)
            .f32(2.5)
            .f32(-3.5)
            .f32(4.25);
        let bytes = enc.finish();
        let extractor = layout
            .compile_paths(&["front_left", "front_right", "rear_left", "rear_right"])
            .unwrap();
        let mut out = Vec::new();
        extractor
            .extract(&bytes, MessageEncoding::Ros1, &mut out)
            .unwrap();
        assert_eq!(out, vec![1.5, 2.5, -3.5, 4.25]);
        assert_eq!(
            layout
                .header_stamp_ns(&bytes, MessageEncoding::Ros1)
                .unwrap(),
            Some(42_000_000_007)
        );
    }
}

const KITCHEN_SINK: &str = "# every feature at once
int32 FOO=1
string GREETING=hello # this hash belongs to the constant
uint8 BAR = 3
bool flag
byte raw
char letter
int8 i8
uint8 u8
float64 after_u8       # CDR must pad 7 bytes before this
int16 i16
uint16 u16
int32 i32
uint32 u32
int64 i64
uint64 u64
float32 f32
string<=8 bounded_name
string[] names
time when
duration how_long
int32[3] fixed
int32[<=4] bounded
int16[] dynamic
bool[2] bools
uint8[4] fixed_bytes
Point[] points
Header header_second
Vector3 default_pkg
================================================================================
MSG: test_pkg/Point
float64 x
float64 y
uint8 tag
================================================================================
MSG: std_msgs/Vector3
float32 a
";

/// Numeric paths into [`KITCHEN_SINK`]: scalars after an odd-sized one, elements of dynamic
/// arrays of structs, a time, a bool, an index past a dynamic array's end.
const KITCHEN_SINK_PATHS: [&str; 8] = [
    "u8",
    "after_u8",
    "points[1].x",
    "points[0].tag",
    "default_pkg.a",
    "when",
    "flag",
    "dynamic[5]",
];

fn encode_kitchen_sink(enc: &mut Encoder) -> Vec<u8> {
    enc.u8(1).u8(0xFE).u8(b'A').u8(0x80).u8(200).f64(6.5);
    enc.u16(0xFFFF)
        .u16(65000)
        .i32(-5)
        .u32(4_000_000_000)
        .i64(-9)
        .u64(1 << 40)
        .f32(0.25);
    enc.string("short").u32(2).string("a").string("bc");
    enc.u32(11).u32(12).i32(-1).i32(-2);
    enc.i32(1).i32(2).i32(3);
    enc.u32(2).i32(10).i32(20);
    enc.u32(3).u16(1).u16(2).u16(3);
    enc.u8(1).u8(0);
    enc.u8(9).u8(8).u8(7).u8(6);
    enc.u32(2);
    enc.f64(1.0).f64(2.0).u8(5);
    enc.f64(3.0).f64(4.0).u8(6);
    enc.u32(77).u32(0).u32(0).string("frame");
    enc.f32(8.5);
    enc.finish()
}

#[test]
fn every_field_kind_decodes_in_every_wire_format() {
    let layout = ros1_layout("test_pkg/KitchenSink", KITCHEN_SINK);
    let encoders = [Encoder::ros1(), Encoder::cdr(false), Encoder::cdr(true)];
    for mut enc in encoders {
        let bytes = encode_kitchen_sink(&mut enc);
        let encoding = enc.encoding();
        let tree =
            decode(&layout, &bytes, encoding).unwrap_or_else(|e| panic!("{encoding:?}: {e}"));
        let get = |path: &str| {
            tree.get_path(path)
                .unwrap_or_else(|| panic!("{path} missing"))
                .clone()
        };
        assert_eq!(get("flag"), Value::Bool(true));
        assert_eq!(get("raw"), Value::U64(0xFE));
        assert_eq!(get("letter"), Value::U64(65));
        assert_eq!(get("i8"), Value::I64(-128));
        assert_eq!(get("u8"), Value::U64(200));
        assert_eq!(get("after_u8"), Value::F64(6.5));
        assert_eq!(get("i16"), Value::I64(-1));
        assert_eq!(get("u16"), Value::U64(65000));
        assert_eq!(get("i32"), Value::I64(-5));
        assert_eq!(get("u32"), Value::U64(4_000_000_000));
        assert_eq!(get("i64"), Value::I64(-9));
        assert_eq!(get("u64"), Value::U64(1 << 40));
        assert_eq!(get("f32"), Value::F64(0.25));
        assert_eq!(get("bounded_name"), Value::Str("short"));
        assert_eq!(get("names[1]"), Value::Str("bc"));
        assert_eq!(get("when"), Value::Time { sec: 11, nsec: 12 });
        assert_eq!(get("how_long"), Value::Time { sec: -1, nsec: -2 });
        assert_eq!(get("fixed[2]"), Value::I64(3));
        assert_eq!(
            get("bounded"),
            Value::Array(vec![Value::I64(10), Value::I64(20)])
        );
        assert_eq!(get("dynamic[2]"), Value::I64(3));
        assert_eq!(
            get("bools"),
            Value::Array(vec![Value::Bool(true), Value::Bool(false)])
        );
        assert_eq!(get("fixed_bytes"), Value::Bytes(&[9, 8, 7, 6]));
        assert_eq!(get("points[1].y"), Value::F64(4.0));
        assert_eq!(get("points[1].tag"), Value::U64(6));
        assert_eq!(get("header_second.seq"), Value::U64(77));
        assert_eq!(get("header_second.frame_id"), Value::Str("frame"));
        assert_eq!(get("default_pkg.a"), Value::F64(8.5));

        let extractor = layout.compile_paths(&KITCHEN_SINK_PATHS).unwrap();
        let mut out = Vec::new();
        extractor.extract(&bytes, encoding, &mut out).unwrap();
        assert_eq!(&out[..7], &[200.0, 6.5, 3.0, 5.0, 8.5, 11.000_000_012, 1.0]);
        assert!(
            out[7].is_nan(),
            "an index past a dynamic array's end reads as NaN"
        );
        assert!(!layout.has_header(), "header_second is not the first field");
    }
}

#[test]
fn ros2_definitions_accept_default_values_and_msg_qualified_names() {
    let text = format!(
        "int32 X_CONST=5\nstring<=10 label \"hello\"\nfloat64 gain 0.5\nint32[] values [1, 2]\n\
         test_pkg/msg/Inner inner\nInner[2] pair\n{SEP}\nMSG: test_pkg/msg/Inner\nuint8 a 0\nfloat64 b\n"
    );
    let layout = ros2_layout("test_pkg/msg/Outer", &text);
    assert_eq!(layout.type_name(), "test_pkg/Outer");
    let mut enc = Encoder::cdr(false);
    enc.string("lbl").f64(0.5).u32(1).i32(4);
    enc.u8(1).f64(2.0).u8(3).f64(4.0).u8(5).f64(6.0);
    let bytes = enc.finish();
    let tree = decode(&layout, &bytes, MessageEncoding::Cdr).unwrap();
    assert_eq!(tree.get_path("label").and_then(Value::as_str), Some("lbl"));
    assert_eq!(
        tree.get_path("pair[1].b").and_then(Value::as_f64),
        Some(6.0)
    );
    assert_eq!(tree.get_path("inner.a").and_then(Value::as_f64), Some(1.0));
}

#[test]
fn definition_errors_name_the_type_and_line() {
    let error = MessageLayout::parse(&schema(
        "pkg/Bad",
        "ros1msg",
        "int32 ok\nfloat64[x] broken\n",
    ))
    .unwrap_err();
    let text = error.to_string();
    assert!(
        text.contains("pkg/Bad") && text.contains("line 2"),
        "{text}"
    );

    let error = MessageLayout::parse(&schema("pkg/Bad", "ros1msg", "int32 ok\nMystery thing\n"))
        .unwrap_err();
    let text = error.to_string();
    assert!(
        text.contains("Mystery") && text.contains("line 2") && text.contains("pkg/Bad"),
        "{text}"
    );

    let error = MessageLayout::parse(&schema("pkg/Bad", "ros2idl", "module x {};")).unwrap_err();
    assert!(error.to_string().contains("ros2idl"));

    let error = MessageLayout::parse(&schema("pkg/Bad", "ros1msg", "lonely\n")).unwrap_err();
    assert!(error.to_string().contains("line 1"));

    let recursive = format!("pkg/Node next\n{SEP}\nMSG: pkg/Node\npkg/Node next\n");
    assert!(MessageLayout::parse(&schema("pkg/Top", "ros1msg", &recursive)).is_err());
}

#[test]
fn missing_field_paths_list_the_fields_that_exist() {
    let layout = ros1_layout("sensor_msgs/Imu", &ros1_imu_text());
    let error = layout
        .compile_paths(&["linear_acceleration.w"])
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("geometry_msgs/Vector3") && error.contains("x, y, z"),
        "{error}"
    );
    let error = layout
        .compile_paths(&["linear_accel.z"])
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("sensor_msgs/Imu") && error.contains("linear_acceleration"),
        "{error}"
    );
    assert!(
        layout.compile_paths(&["linear_acceleration"]).is_err(),
        "a struct is not a number"
    );
    assert!(
        layout.compile_paths(&["orientation_covariance"]).is_err(),
        "an array needs an index"
    );
    assert!(
        layout
            .compile_paths(&["orientation_covariance[9]"])
            .is_err(),
        "index out of a fixed array"
    );
    assert!(
        layout.compile_paths(&["header.frame_id"]).is_err(),
        "strings are not numbers"
    );
}

/// Tiny deterministic generator so the fuzz tests need no extra crate.
pub(crate) struct XorShift(pub u64);

impl XorShift {
    pub fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

#[test]
fn truncated_and_corrupted_messages_give_errors_not_panics() {
    let layout = ros1_layout("test_pkg/KitchenSink", KITCHEN_SINK);
    let extractor = layout
        .compile_paths(&["u8", "points[1].x", "default_pkg.a"])
        .unwrap();
    let mut rng = XorShift(0x9E37_79B9_7F4A_7C15);
    for mut enc in [Encoder::ros1(), Encoder::cdr(false), Encoder::cdr(true)] {
        let bytes = encode_kitchen_sink(&mut enc);
        let encoding = enc.encoding();
        for cut in 0..bytes.len() {
            assert!(
                decode(&layout, &bytes[..cut], encoding).is_err(),
                "cut at {cut} must fail"
            );
            let mut out = Vec::new();
            let _ = extractor.extract(&bytes[..cut], encoding, &mut out);
            let _ = layout.header_stamp_ns(&bytes[..cut], encoding);
        }
        for _ in 0..2000 {
            let mut damaged = bytes.clone();
            for _ in 0..1 + rng.below(4) {
                let at = rng.below(damaged.len());
                damaged[at] = rng.next() as u8;
            }
            let _ = decode(&layout, &damaged, encoding);
            let mut out = Vec::new();
            let _ = extractor.extract(&damaged, encoding, &mut out);
        }
    }
    // A count claiming four billion elements is refused up front.
    let mut enc = Encoder::ros1();
    enc.u32(u32::MAX);
    let layout = ros1_layout("pkg/Big", "float64[] values\n");
    assert!(matches!(
        decode(&layout, &enc.finish(), MessageEncoding::Ros1),
        Err(DecodeError::ImpossibleLength { .. })
    ));
}

#[test]
fn layout_cache_compiles_each_schema_once() {
    let mut cache = LayoutCache::new();
    let imu = Arc::new(schema("sensor_msgs/Imu", "ros1msg", &ros1_imu_text()));
    let first = cache.get(&imu).unwrap();
    assert!(Arc::ptr_eq(&first, &cache.get(&imu).unwrap()));
    let same_text = Arc::new(schema("sensor_msgs/Imu", "ros1msg", &ros1_imu_text()));
    assert!(Arc::ptr_eq(&first, &cache.get(&same_text).unwrap()));
    let broken = Arc::new(schema("pkg/Bad", "ros1msg", "Mystery m\n"));
    assert!(cache.get(&broken).is_err());
    assert!(cache.get(&broken).is_err(), "errors are cached too");
}

#[test]
fn the_flat_program_reads_what_the_plan_reads_on_every_prefix_of_a_message() {
    let imu_ros1 = ros1_layout("sensor_msgs/Imu", &ros1_imu_text());
    let imu_ros2 = ros2_layout("sensor_msgs/msg/Imu", &ros2_imu_text());
    let sink = ros1_layout("test_pkg/KitchenSink", KITCHEN_SINK);
    let sink_paths: Vec<&str> = KITCHEN_SINK_PATHS
        .iter()
        .copied()
        .chain(["how_long.nsec", "fixed[2]", "header_second.stamp.sec"])
        .collect();
    let mut cases = vec![
        (
            Arc::clone(&imu_ros1),
            encode_imu(&mut Encoder::ros1(), "imu_link"),
            &IMU_PATHS[..],
        ),
        (
            Arc::clone(&imu_ros2),
            encode_imu(&mut Encoder::cdr(false), "imu_link"),
            &IMU_PATHS[..],
        ),
        (
            imu_ros2,
            encode_imu(&mut Encoder::cdr(true), "a"),
            &["linear_acceleration.z"][..],
        ),
    ];
    for mut enc in [Encoder::ros1(), Encoder::cdr(false), Encoder::cdr(true)] {
        cases.push((
            Arc::clone(&sink),
            encode_kitchen_sink(&mut enc),
            &sink_paths[..],
        ));
    }
    let encoding_of = |layout: &MessageLayout| match layout.flavor {
        super::msgdef::DefinitionFlavor::Ros1 => MessageEncoding::Ros1,
        super::msgdef::DefinitionFlavor::Ros2 => MessageEncoding::Cdr,
    };
    for (case, (layout, bytes, paths)) in cases.iter().enumerate() {
        // The kitchen sink is a ROS 1 definition encoded three ways.
        let encoding = if case >= 3 {
            [
                MessageEncoding::Ros1,
                MessageEncoding::Cdr,
                MessageEncoding::Cdr,
            ][case - 3]
        } else {
            encoding_of(layout)
        };
        let extractor = layout.compile_paths(paths).unwrap();
        let mut walked = 0;
        for cut in 0..=bytes.len() {
            let prefix = &bytes[..cut];
            let (mut by_program, mut by_plan) = (Vec::new(), Vec::new());
            let program = extractor.extract(prefix, encoding, &mut by_program);
            let plan = extractor.extract_by_plan(prefix, encoding, &mut by_plan);
            let bits = |values: &[f64]| values.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            match (program, plan) {
                (Ok(()), Ok(())) => {
                    assert_eq!(bits(&by_program), bits(&by_plan), "case {case}, cut {cut}");
                    walked += 1;
                }
                (Err(a), Err(b)) => {
                    assert_eq!(a.to_string(), b.to_string(), "case {case}, cut {cut}")
                }
                (a, b) => panic!("case {case}, cut {cut}: program {a:?}, plan {b:?}"),
            }
            if layout.has_header() {
                let stamp = layout
                    .compile_paths(&["header.stamp.sec", "header.stamp.nsec"])
                    .unwrap();
                let mut parts = Vec::new();
                let by_plan = stamp
                    .extract_by_plan(prefix, encoding, &mut parts)
                    .map(|()| {
                        let (sec, nsec) = (parts[0], parts[1]);
                        let unset = sec < 0.0 || nsec < 0.0 || (sec == 0.0 && nsec == 0.0);
                        (!unset).then(|| sec as u64 * 1_000_000_000 + nsec as u64)
                    });
                assert_eq!(
                    layout
                        .header_stamp_ns(prefix, encoding)
                        .map_err(|e| e.to_string()),
                    by_plan.map_err(|e| e.to_string()),
                    "case {case}, cut {cut}"
                );
            }
        }
        assert!(walked >= 1, "case {case}: the whole message extracts");
    }
}
