//! The ROS 2 messages a recording holds: `sensor_msgs/msg/PointCloud2`
//! scans and the pose messages (`nav_msgs/msg/Odometry`,
//! `geometry_msgs/msg/PoseStamped`, `tf2_msgs/msg/TFMessage`), decoded from
//! CDR by hand, and written back for `simulate --mcap` and the tests.
//!
//! A PointCloud2 is read as its own `fields` describe it: x, y, z at any
//! offset, FLOAT32 or FLOAT64, in either byte order, with any `point_step`
//! and `row_step`. Points with a non-finite coordinate are dropped (what a
//! driver's `is_dense = false` means). A layout that cannot hold what it
//! claims (a field past `point_step`, rows past `data`) is an error, never
//! a read out of bounds.
//!
//! Not a general ROS 2 message library: only these layouts, and no IDL.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use super::cdr::{CdrReader, CdrResult, CdrWriter};
use crate::cloud::PointCloud;
use crate::pose::Pose;

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Header {
    /// `stamp` as nanoseconds since the epoch (or the clock's zero).
    pub stamp_ns: i64,
    pub frame_id: String,
}

impl Header {
    fn read(r: &mut CdrReader) -> CdrResult<Header> {
        let sec = r.i32("header.stamp.sec")?;
        let nanosec = r.u32("header.stamp.nanosec")?;
        let frame_id = r.string("header.frame_id")?;
        Ok(Header {
            stamp_ns: sec as i64 * 1_000_000_000 + nanosec as i64,
            frame_id,
        })
    }

    fn write(&self, w: &mut CdrWriter) {
        w.i32(self.stamp_ns.div_euclid(1_000_000_000) as i32);
        w.u32(self.stamp_ns.rem_euclid(1_000_000_000) as u32);
        w.string(&self.frame_id);
    }

    /// The stamp in seconds, the unit pose files use.
    pub fn seconds(&self) -> f64 {
        seconds(self.stamp_ns)
    }
}

/// Nanoseconds as seconds.
pub fn seconds(ns: i64) -> f64 {
    // a division is correctly rounded: 100 s stays 100.0, not 100.00000000000001
    ns as f64 / 1e9
}

/// `sensor_msgs/msg/PointField` datatypes.
pub mod datatype {
    pub const INT8: u8 = 1;
    pub const UINT8: u8 = 2;
    pub const INT16: u8 = 3;
    pub const UINT16: u8 = 4;
    pub const INT32: u8 = 5;
    pub const UINT32: u8 = 6;
    pub const FLOAT32: u8 = 7;
    pub const FLOAT64: u8 = 8;

    /// Bytes of one value, or `None` for a code the message format lacks.
    pub fn size(t: u8) -> Option<u32> {
        match t {
            INT8 | UINT8 => Some(1),
            INT16 | UINT16 => Some(2),
            INT32 | UINT32 | FLOAT32 => Some(4),
            FLOAT64 => Some(8),
            _ => None,
        }
    }
}

/// `sensor_msgs/msg/PointField`.
#[derive(Debug, Clone, PartialEq)]
pub struct PointField {
    pub name: String,
    pub offset: u32,
    pub datatype: u8,
    pub count: u32,
}

impl PointField {
    pub fn new(name: &str, offset: u32, datatype: u8) -> PointField {
        PointField {
            name: name.into(),
            offset,
            datatype,
            count: 1,
        }
    }
}

/// `sensor_msgs/msg/PointCloud2`, with `data` borrowed from the message.
#[derive(Debug, Clone)]
pub struct PointCloud2<'a> {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub is_bigendian: bool,
    pub point_step: u32,
    pub row_step: u32,
    pub data: &'a [u8],
    pub is_dense: bool,
}

/// A field located for reading: where it is, and how to read one value.
#[derive(Clone, Copy)]
struct Column {
    offset: usize,
    datatype: u8,
}

impl<'a> PointCloud2<'a> {
    pub fn decode(bytes: &'a [u8]) -> CdrResult<PointCloud2<'a>> {
        let mut r = CdrReader::new(bytes)?;
        let header = Header::read(&mut r)?;
        let height = r.u32("height")?;
        let width = r.u32("width")?;
        // a field is at least a name's length, offset, type and count
        let n = r.len("fields", 13)?;
        let mut fields = Vec::with_capacity(n);
        for _ in 0..n {
            fields.push(PointField {
                name: r.string("fields[].name")?,
                offset: r.u32("fields[].offset")?,
                datatype: r.u8("fields[].datatype")?,
                count: r.u32("fields[].count")?,
            });
        }
        let is_bigendian = r.bool("is_bigendian")?;
        let point_step = r.u32("point_step")?;
        let row_step = r.u32("row_step")?;
        let data = r.bytes("data")?;
        let is_dense = r.bool("is_dense")?;
        Ok(PointCloud2 {
            header,
            height,
            width,
            fields,
            is_bigendian,
            point_step,
            row_step,
            data,
            is_dense,
        })
    }

    /// The message as CDR, as it stands: a test may make it lie.
    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new(false);
        self.header.write(&mut w);
        w.u32(self.height);
        w.u32(self.width);
        w.u32(self.fields.len() as u32);
        for f in &self.fields {
            w.string(&f.name);
            w.u32(f.offset);
            w.u8(f.datatype);
            w.u32(f.count);
        }
        w.bool(self.is_bigendian);
        w.u32(self.point_step);
        w.u32(self.row_step);
        w.bytes(self.data);
        w.bool(self.is_dense);
        w.finish()
    }

    fn column(&self, name: &str, xyz: bool) -> CdrResult<Option<Column>> {
        let Some(f) = self.fields.iter().find(|f| f.name == name) else {
            return Ok(None);
        };
        let size = datatype::size(f.datatype).ok_or_else(|| {
            format!(
                "field {name}: datatype {} is not a PointField type",
                f.datatype
            )
        })?;
        if xyz && !matches!(f.datatype, datatype::FLOAT32 | datatype::FLOAT64) {
            return Err(format!(
                "field {name}: datatype {} is not FLOAT32 (7) or FLOAT64 (8)",
                f.datatype
            ));
        }
        if f.count == 0 {
            return Err(format!("field {name}: count 0"));
        }
        if f.offset as u64 + size as u64 > self.point_step as u64 {
            return Err(format!(
                "field {name} at offset {} ({size} bytes) does not fit point_step {}",
                f.offset, self.point_step
            ));
        }
        Ok(Some(Column {
            offset: f.offset as usize,
            datatype: f.datatype,
        }))
    }

    /// The points, in row-major order, with non-finite ones dropped;
    /// intensity and ring when the message has them.
    pub fn to_cloud(&self) -> CdrResult<PointCloud> {
        let mut xyz = [None; 3];
        for (k, name) in ["x", "y", "z"].iter().enumerate() {
            xyz[k] = self.column(name, true)?;
        }
        let [Some(x), Some(y), Some(z)] = xyz else {
            let missing: Vec<&str> = ["x", "y", "z"]
                .iter()
                .zip(&xyz)
                .filter(|(_, c)| c.is_none())
                .map(|(n, _)| *n)
                .collect();
            let have: Vec<&str> = self.fields.iter().map(|f| f.name.as_str()).collect();
            return Err(format!(
                "no {} field (the fields are {have:?})",
                missing.join(", ")
            ));
        };
        let intensity = self.column("intensity", false)?;
        let ring = self.column("ring", false)?;
        let (step, row) = (self.point_step as u64, self.row_step as u64);
        if self.width > 0 && step == 0 {
            return Err("point_step 0".into());
        }
        if self.width as u64 * step > row && self.height > 1 {
            return Err(format!(
                "row_step {row} is less than width {} × point_step {step}",
                self.width
            ));
        }
        // the last row needs only its points, not the whole row_step
        let need = if self.height == 0 || self.width == 0 {
            0
        } else {
            (self.height as u64 - 1) * row + self.width as u64 * step
        };
        if need > self.data.len() as u64 {
            return Err(format!(
                "{} × {} points of {step} bytes (row_step {row}) need {need} bytes, data has {}",
                self.height,
                self.width,
                self.data.len()
            ));
        }
        let n = self.height as usize * self.width as usize;
        let mut points = Vec::with_capacity(n);
        let mut values = intensity.map(|_| Vec::with_capacity(n));
        let mut rings = ring.map(|_| Vec::with_capacity(n));
        let big = self.is_bigendian;
        // FLOAT32 coordinates (nearly every driver) are read as f32, not
        // through f64: the generic path costs 1.5× on a 110k-point scan
        let all_f32 = [x, y, z].iter().all(|c| c.datatype == datatype::FLOAT32);
        let f32_at = |p: &[u8], c: Column| {
            let mut a = [0u8; 4];
            a.copy_from_slice(&p[c.offset..c.offset + 4]);
            if big {
                a.reverse();
            }
            f32::from_le_bytes(a)
        };
        let mut each = |coords: &dyn Fn(&[u8]) -> [f32; 3]| {
            for r in 0..self.height as usize {
                let row = &self.data[r * self.row_step as usize..];
                for c in 0..self.width as usize {
                    let p = &row[c * step as usize..][..step as usize];
                    // a FLOAT64 beyond f32's range is no real return either
                    let f = coords(p);
                    if !f.iter().all(|c| c.is_finite()) {
                        continue;
                    }
                    points.push(f);
                    if let (Some(col), Some(out)) = (intensity, values.as_mut()) {
                        out.push(read(p, col, big) as f32);
                    }
                    if let (Some(col), Some(out)) = (ring, rings.as_mut()) {
                        out.push(read(p, col, big).clamp(0.0, u16::MAX as f64) as u16);
                    }
                }
            }
        };
        if all_f32 {
            each(&|p| [f32_at(p, x), f32_at(p, y), f32_at(p, z)]);
        } else {
            each(&|p| [read(p, x, big), read(p, y, big), read(p, z, big)].map(|v| v as f32));
        }
        let mut cloud = PointCloud::from_points(points);
        cloud.intensity = values;
        cloud.ring = rings;
        Ok(cloud)
    }
}

/// One value of a column, whatever its type, as f64.
fn read(p: &[u8], c: Column, big: bool) -> f64 {
    fn get<const N: usize>(p: &[u8], at: usize, big: bool) -> [u8; N] {
        let mut a = [0u8; N];
        a.copy_from_slice(&p[at..at + N]);
        if big {
            a.reverse();
        }
        a
    }
    let at = c.offset;
    match c.datatype {
        datatype::INT8 => p[at] as i8 as f64,
        datatype::UINT8 => p[at] as f64,
        datatype::INT16 => i16::from_le_bytes(get(p, at, big)) as f64,
        datatype::UINT16 => u16::from_le_bytes(get(p, at, big)) as f64,
        datatype::INT32 => i32::from_le_bytes(get(p, at, big)) as f64,
        datatype::UINT32 => u32::from_le_bytes(get(p, at, big)) as f64,
        datatype::FLOAT32 => f32::from_le_bytes(get(p, at, big)) as f64,
        _ => f64::from_le_bytes(get(p, at, big)),
    }
}

/// How [`encode_pointcloud2`] lays a cloud out.
#[derive(Debug, Clone)]
pub struct CloudLayout {
    /// Fields named x, y, z, intensity take those values; any other
    /// (padding a driver leaves, `t`, `ring`) is written as 0.
    pub fields: Vec<PointField>,
    pub point_step: u32,
    /// Extra bytes at the end of every row.
    pub row_padding: u32,
    pub big_endian: bool,
    /// Rows of an organized cloud (1: unorganized); the points are
    /// padded with NaN to fill the last row.
    pub height: u32,
}

impl CloudLayout {
    /// x, y, z, intensity as FLOAT32 in 16 bytes, unorganized: what
    /// `simulate --mcap` writes, and the KITTI `.bin` layout.
    pub fn xyzi_f32() -> CloudLayout {
        CloudLayout {
            fields: ["x", "y", "z", "intensity"]
                .iter()
                .enumerate()
                .map(|(k, n)| PointField::new(n, 4 * k as u32, datatype::FLOAT32))
                .collect(),
            point_step: 16,
            row_padding: 0,
            big_endian: false,
            height: 1,
        }
    }
}

/// A PointCloud2 message (CDR) of `points` (x, y, z, intensity).
pub fn encode_pointcloud2(header: &Header, points: &[[f64; 4]], layout: &CloudLayout) -> Vec<u8> {
    let height = layout.height.max(1) as usize;
    let width = points.len().div_ceil(height);
    let step = layout.point_step as usize;
    let row_step = width * step + layout.row_padding as usize;
    let mut data = vec![0u8; row_step * height];
    for k in 0..width * height {
        let v = points.get(k).copied().unwrap_or([f64::NAN; 4]);
        let at = (k / width) * row_step + (k % width) * step;
        for f in &layout.fields {
            let value = match f.name.as_str() {
                "x" => v[0],
                "y" => v[1],
                "z" => v[2],
                "intensity" => v[3],
                _ => 0.0,
            };
            write_value(
                &mut data[at + f.offset as usize..],
                f.datatype,
                value,
                layout.big_endian,
            );
        }
    }
    let is_dense =
        width * height == points.len() && points.iter().all(|p| p.iter().all(|v| v.is_finite()));
    PointCloud2 {
        header: header.clone(),
        height: height as u32,
        width: width as u32,
        fields: layout.fields.clone(),
        is_bigendian: layout.big_endian,
        point_step: layout.point_step,
        row_step: row_step as u32,
        data: &data,
        is_dense,
    }
    .encode()
}

fn write_value(out: &mut [u8], t: u8, v: f64, big: bool) {
    let mut put = |le: &[u8]| {
        let n = le.len();
        out[..n].copy_from_slice(le);
        if big {
            out[..n].reverse();
        }
    };
    match t {
        datatype::INT8 => put(&(v as i8).to_le_bytes()),
        datatype::UINT8 => put(&(v as u8).to_le_bytes()),
        datatype::INT16 => put(&(v as i16).to_le_bytes()),
        datatype::UINT16 => put(&(v as u16).to_le_bytes()),
        datatype::INT32 => put(&(v as i32).to_le_bytes()),
        datatype::UINT32 => put(&(v as u32).to_le_bytes()),
        datatype::FLOAT32 => put(&(v as f32).to_le_bytes()),
        _ => put(&v.to_le_bytes()),
    }
}

/// A pose message's content: the child frame's pose in the header's frame.
#[derive(Debug, Clone, PartialEq)]
pub struct StampedPose {
    pub header: Header,
    /// Odometry's and TF's `child_frame_id`; empty for a PoseStamped.
    pub child_frame_id: String,
    pub pose: Pose,
}

fn read_pose(r: &mut CdrReader, what: &str) -> CdrResult<Pose> {
    let t = Vector3::new(r.f64(what)?, r.f64(what)?, r.f64(what)?);
    let (x, y, z, w) = (r.f64(what)?, r.f64(what)?, r.f64(what)?, r.f64(what)?);
    let q = Quaternion::new(w, x, y, z);
    let finite = t.iter().chain(q.coords.iter()).all(|v| v.is_finite());
    if !finite || q.norm() < 1e-9 {
        return Err(format!(
            "{what}: not a pose (position {t:?}, quaternion x {x} y {y} z {z} w {w})"
        ));
    }
    Ok(Pose::from_parts(t, UnitQuaternion::from_quaternion(q)))
}

fn write_pose(w: &mut CdrWriter, p: &Pose) {
    let t = p.translation();
    let q = p.0.rotation.quaternion();
    for v in [t.x, t.y, t.z, q.i, q.j, q.k, q.w] {
        w.f64(v);
    }
}

/// `nav_msgs/msg/Odometry` (the twist and covariances are not read).
pub fn decode_odometry(bytes: &[u8]) -> CdrResult<StampedPose> {
    let mut r = CdrReader::new(bytes)?;
    let header = Header::read(&mut r)?;
    let child_frame_id = r.string("child_frame_id")?;
    let pose = read_pose(&mut r, "pose.pose")?;
    Ok(StampedPose {
        header,
        child_frame_id,
        pose,
    })
}

/// An Odometry message with zero twist and covariances.
pub fn encode_odometry(p: &StampedPose) -> Vec<u8> {
    let mut w = CdrWriter::new(false);
    p.header.write(&mut w);
    w.string(&p.child_frame_id);
    write_pose(&mut w, &p.pose);
    for _ in 0..36 + 6 + 36 {
        w.f64(0.0);
    }
    w.finish()
}

/// `geometry_msgs/msg/PoseStamped`.
pub fn decode_pose_stamped(bytes: &[u8]) -> CdrResult<StampedPose> {
    let mut r = CdrReader::new(bytes)?;
    let header = Header::read(&mut r)?;
    let pose = read_pose(&mut r, "pose")?;
    Ok(StampedPose {
        header,
        child_frame_id: String::new(),
        pose,
    })
}

pub fn encode_pose_stamped(p: &StampedPose) -> Vec<u8> {
    let mut w = CdrWriter::new(false);
    p.header.write(&mut w);
    write_pose(&mut w, &p.pose);
    w.finish()
}

/// `tf2_msgs/msg/TFMessage`: its transforms, each a parent → child edge.
pub fn decode_tf(bytes: &[u8]) -> CdrResult<Vec<StampedPose>> {
    let mut r = CdrReader::new(bytes)?;
    // a TransformStamped is at least a header and 7 doubles
    let n = r.len("transforms", 8 + 8 + 4 + 56)?;
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let header = Header::read(&mut r)?;
        let child_frame_id = r.string("transforms[].child_frame_id")?;
        let pose = read_pose(&mut r, "transforms[].transform")?;
        out.push(StampedPose {
            header,
            child_frame_id,
            pose,
        });
    }
    Ok(out)
}

pub fn encode_tf(transforms: &[StampedPose]) -> Vec<u8> {
    let mut w = CdrWriter::new(false);
    w.u32(transforms.len() as u32);
    for t in transforms {
        t.header.write(&mut w);
        w.string(&t.child_frame_id);
        write_pose(&mut w, &t.pose);
    }
    w.finish()
}

/// The message types, by their rosbag2 schema names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MessageType {
    PointCloud2,
    Odometry,
    PoseStamped,
    TfMessage,
}

impl MessageType {
    pub const ALL: [MessageType; 4] = [
        MessageType::PointCloud2,
        MessageType::Odometry,
        MessageType::PoseStamped,
        MessageType::TfMessage,
    ];

    pub fn name(self) -> &'static str {
        match self {
            MessageType::PointCloud2 => "sensor_msgs/msg/PointCloud2",
            MessageType::Odometry => "nav_msgs/msg/Odometry",
            MessageType::PoseStamped => "geometry_msgs/msg/PoseStamped",
            MessageType::TfMessage => "tf2_msgs/msg/TFMessage",
        }
    }

    /// The type a schema name means; ROS 1 style names (without `/msg/`)
    /// are accepted too, as some converters write them.
    pub fn from_name(name: &str) -> Option<MessageType> {
        let canonical = name.replacen('/', "/msg/", usize::from(!name.contains("/msg/")));
        MessageType::ALL.into_iter().find(|t| t.name() == canonical)
    }

    /// The `ros2msg` schema text rosbag2 writes: the type's definition,
    /// then every type it uses, each after a line of `=` and `MSG: name`.
    pub fn schema(self) -> String {
        let deps: &[(&str, &str)] = match self {
            MessageType::PointCloud2 => &[
                ("std_msgs/Header", HEADER_MSG),
                ("builtin_interfaces/Time", TIME_MSG),
                ("sensor_msgs/PointField", POINT_FIELD_MSG),
            ],
            MessageType::Odometry => &[
                ("std_msgs/Header", HEADER_MSG),
                ("builtin_interfaces/Time", TIME_MSG),
                ("geometry_msgs/PoseWithCovariance", POSE_COV_MSG),
                ("geometry_msgs/Pose", POSE_MSG),
                ("geometry_msgs/Point", POINT_MSG),
                ("geometry_msgs/Quaternion", QUATERNION_MSG),
                ("geometry_msgs/TwistWithCovariance", TWIST_COV_MSG),
                ("geometry_msgs/Twist", TWIST_MSG),
                ("geometry_msgs/Vector3", VECTOR3_MSG),
            ],
            MessageType::PoseStamped => &[
                ("std_msgs/Header", HEADER_MSG),
                ("builtin_interfaces/Time", TIME_MSG),
                ("geometry_msgs/Pose", POSE_MSG),
                ("geometry_msgs/Point", POINT_MSG),
                ("geometry_msgs/Quaternion", QUATERNION_MSG),
            ],
            MessageType::TfMessage => &[
                ("geometry_msgs/TransformStamped", TRANSFORM_STAMPED_MSG),
                ("std_msgs/Header", HEADER_MSG),
                ("builtin_interfaces/Time", TIME_MSG),
                ("geometry_msgs/Transform", TRANSFORM_MSG),
                ("geometry_msgs/Vector3", VECTOR3_MSG),
                ("geometry_msgs/Quaternion", QUATERNION_MSG),
            ],
        };
        let main = match self {
            MessageType::PointCloud2 => POINT_CLOUD2_MSG,
            MessageType::Odometry => ODOMETRY_MSG,
            MessageType::PoseStamped => POSE_STAMPED_MSG,
            MessageType::TfMessage => TF_MESSAGE_MSG,
        };
        let mut s = main.to_string();
        for (name, text) in deps {
            s.push_str(&format!("\n{}\nMSG: {name}\n{text}", "=".repeat(80)));
        }
        s
    }
}

const TIME_MSG: &str = "int32 sec\nuint32 nanosec\n";
const HEADER_MSG: &str = "builtin_interfaces/Time stamp\nstring frame_id\n";
const POINT_FIELD_MSG: &str = "uint8 INT8    = 1\nuint8 UINT8   = 2\nuint8 INT16   = 3\nuint8 UINT16  = 4\nuint8 INT32   = 5\nuint8 UINT32  = 6\nuint8 FLOAT32 = 7\nuint8 FLOAT64 = 8\nstring name\nuint32 offset\nuint8  datatype\nuint32 count\n";
const POINT_CLOUD2_MSG: &str = "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool    is_bigendian\nuint32  point_step\nuint32  row_step\nuint8[] data\nbool is_dense\n";
const POINT_MSG: &str = "float64 x\nfloat64 y\nfloat64 z\n";
const VECTOR3_MSG: &str = "float64 x\nfloat64 y\nfloat64 z\n";
const QUATERNION_MSG: &str = "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n";
const POSE_MSG: &str = "Point position\nQuaternion orientation\n";
const POSE_COV_MSG: &str = "Pose pose\nfloat64[36] covariance\n";
const TWIST_MSG: &str = "Vector3  linear\nVector3  angular\n";
const TWIST_COV_MSG: &str = "Twist twist\nfloat64[36] covariance\n";
const ODOMETRY_MSG: &str = "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n";
const POSE_STAMPED_MSG: &str = "std_msgs/Header header\nPose pose\n";
const TRANSFORM_MSG: &str = "Vector3 translation\nQuaternion rotation\n";
const TRANSFORM_STAMPED_MSG: &str =
    "std_msgs/Header header\nstring child_frame_id\nTransform transform\n";
const TF_MESSAGE_MSG: &str = "geometry_msgs/TransformStamped[] transforms\n";

#[cfg(test)]
mod tests {
    use super::*;

    fn header() -> Header {
        Header {
            stamp_ns: 1_700_000_000_123_456_789,
            frame_id: "velodyne".into(),
        }
    }

    #[test]
    fn pose_messages_round_trip() {
        let p = StampedPose {
            header: header(),
            child_frame_id: "base_link".into(),
            pose: Pose::from_parts(
                Vector3::new(1.0, -2.0, 3.5),
                UnitQuaternion::from_euler_angles(0.1, -0.2, 2.9),
            ),
        };
        assert_eq!(decode_odometry(&encode_odometry(&p)).unwrap(), p);
        let tf = vec![p.clone(), p.clone()];
        assert_eq!(decode_tf(&encode_tf(&tf)).unwrap(), tf);
        let ps = decode_pose_stamped(&encode_pose_stamped(&p)).unwrap();
        assert_eq!((ps.header, ps.pose), (p.header, p.pose));
    }

    #[test]
    fn a_negative_stamp_keeps_its_nanoseconds_positive() {
        let h = Header {
            stamp_ns: -1_500_000_000,
            frame_id: String::new(),
        };
        let mut w = CdrWriter::new(false);
        h.write(&mut w);
        let b = w.finish();
        assert_eq!(Header::read(&mut CdrReader::new(&b).unwrap()).unwrap(), h);
    }

    #[test]
    fn type_names_with_or_without_msg() {
        assert_eq!(
            MessageType::from_name("sensor_msgs/PointCloud2"),
            Some(MessageType::PointCloud2)
        );
        assert_eq!(
            MessageType::from_name("nav_msgs/msg/Odometry"),
            Some(MessageType::Odometry)
        );
        assert_eq!(MessageType::from_name("std_msgs/msg/String"), None);
    }
}
