//! ROS 1 message serialisation (what a bag's message data holds): fields in definition order,
//! little-endian, no alignment; `string` and `T[]` are a `u32` length then the elements, `T[N]`
//! the N elements; `time` and `duration` two 32-bit words. [`Reader`] reads the primitives with
//! bounds checks; [`msgs`] decodes the standard messages the importers read, each checked by
//! its MD5 (the definition's hash: a different layout has a different one).

use crate::record::Time;

/// Why message bytes are not the message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("{what}: needs {need} bytes at byte {at}, the message has {len}")]
    Short { what: &'static str, at: usize, need: usize, len: usize },
    #[error("{what}: not UTF-8 (at byte {at})")]
    Utf8 { what: &'static str, at: usize },
    #[error("{what}: {n} elements of {size} bytes at byte {at} do not fit in the {len} bytes of the message")]
    Array { what: &'static str, at: usize, n: u32, size: usize, len: usize },
    #[error("{extra} bytes after the end of the message")]
    Trailing { extra: usize },
}

/// Reads ROS 1 serialised fields off a message.
#[derive(Debug, Clone)]
pub struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
}

/// One reader method per primitive: its little-endian bytes, named after its type.
macro_rules! little_endian_readers {
    ($($t:ident),*) => {$(
        pub fn $t(&mut self, what: &'static str) -> Result<$t, DecodeError> {
            self.array(what).map($t::from_le_bytes)
        }
    )*};
}

impl<'a> Reader<'a> {
    pub fn new(data: &'a [u8]) -> Reader<'a> {
        Reader { data, pos: 0 }
    }

    pub fn position(&self) -> usize {
        self.pos
    }

    /// What is left after the fields read so far.
    pub fn rest(&self) -> &'a [u8] {
        &self.data[self.pos..]
    }

    /// A whole message read by `f`: `Trailing` if `f` leaves bytes.
    pub fn whole<T>(data: &'a [u8], f: impl FnOnce(&mut Reader<'a>) -> Result<T, DecodeError>) -> Result<T, DecodeError> {
        let mut r = Reader::new(data);
        let v = f(&mut r)?;
        r.finish()?;
        Ok(v)
    }

    /// Every byte read: `Trailing` otherwise.
    pub fn finish(&self) -> Result<(), DecodeError> {
        match self.data.len() - self.pos {
            0 => Ok(()),
            extra => Err(DecodeError::Trailing { extra }),
        }
    }

    pub fn bytes(&mut self, n: usize, what: &'static str) -> Result<&'a [u8], DecodeError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.data.len()).ok_or(DecodeError::Short { what, at: self.pos, need: n, len: self.data.len() })?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn array<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], DecodeError> {
        Ok(self.bytes(N, what)?.try_into().expect("N bytes"))
    }

    pub fn u8(&mut self, what: &'static str) -> Result<u8, DecodeError> {
        Ok(self.array::<1>(what)?[0])
    }
    pub fn bool(&mut self, what: &'static str) -> Result<bool, DecodeError> {
        Ok(self.u8(what)? != 0)
    }
    little_endian_readers!(u16, u32, i32, u64, f32, f64);
    pub fn time(&mut self, what: &'static str) -> Result<Time, DecodeError> {
        self.array(what).map(Time::from_le)
    }

    /// A `u32` element count whose elements (`size` bytes each) fit in what is left.
    pub fn count(&mut self, size: usize, what: &'static str) -> Result<usize, DecodeError> {
        let at = self.pos;
        let n = self.u32(what)?;
        if (n as u64) * (size as u64) > (self.data.len() - self.pos) as u64 {
            return Err(DecodeError::Array { what, at, n, size, len: self.data.len() });
        }
        Ok(n as usize)
    }

    pub fn string(&mut self, what: &'static str) -> Result<&'a str, DecodeError> {
        let n = self.count(1, what)?;
        let at = self.pos;
        std::str::from_utf8(self.bytes(n, what)?).map_err(|_| DecodeError::Utf8 { what, at })
    }

    /// `uint8[]`, borrowed.
    pub fn u8_seq(&mut self, what: &'static str) -> Result<&'a [u8], DecodeError> {
        let n = self.count(1, what)?;
        self.bytes(n, what)
    }

    /// `float64[]`.
    pub fn f64_seq(&mut self, what: &'static str) -> Result<Vec<f64>, DecodeError> {
        let n = self.count(8, what)?;
        (0..n).map(|_| self.f64(what)).collect()
    }

    /// `float64[N]`.
    pub fn f64_fixed<const N: usize>(&mut self, what: &'static str) -> Result<[f64; N], DecodeError> {
        let mut a = [0.0; N];
        for v in &mut a {
            *v = self.f64(what)?;
        }
        Ok(a)
    }
}

/// Standard ROS 1 messages, decoded from their serialised bytes.
pub mod msgs {
    use super::{DecodeError, Reader};
    use crate::record::Time;

    /// A message type as a bag's connection names it, with the MD5 of its definition.
    pub trait Ros1Type {
        const DATATYPE: &'static str;
        const MD5: &'static str;
    }

    macro_rules! ros1_type {
        ($t:ty, $name:literal, $md5:literal) => {
            impl Ros1Type for $t {
                const DATATYPE: &'static str = $name;
                const MD5: &'static str = $md5;
            }
        };
    }

    /// `std_msgs/Header`.
    #[derive(Debug, Clone, PartialEq)]
    pub struct Header<'a> {
        pub seq: u32,
        pub stamp: Time,
        pub frame_id: &'a str,
    }

    impl<'a> Header<'a> {
        pub fn read(r: &mut Reader<'a>) -> Result<Header<'a>, DecodeError> {
            Ok(Header { seq: r.u32("header.seq")?, stamp: r.time("header.stamp")?, frame_id: r.string("header.frame_id")? })
        }
    }

    /// `sensor_msgs/Image`. `trailing` is what follows the declared fields: librealsense 2.5x
    /// appends a `float32` depth unit to the depth images it records, outside the definition
    /// (the MD5 stays the standard one).
    #[derive(Debug, Clone, PartialEq)]
    pub struct Image<'a> {
        pub header: Header<'a>,
        pub height: u32,
        pub width: u32,
        pub encoding: &'a str,
        pub is_bigendian: u8,
        pub step: u32,
        pub data: &'a [u8],
        pub trailing: &'a [u8],
    }
    ros1_type!(Image<'_>, "sensor_msgs/Image", "060021388200f6f0f447d0fcd9c64743");

    impl<'a> Image<'a> {
        pub fn decode(b: &'a [u8]) -> Result<Image<'a>, DecodeError> {
            let mut r = Reader::new(b);
            Ok(Image {
                header: Header::read(&mut r)?,
                height: r.u32("height")?,
                width: r.u32("width")?,
                encoding: r.string("encoding")?,
                is_bigendian: r.u8("is_bigendian")?,
                step: r.u32("step")?,
                data: r.u8_seq("data")?,
                trailing: r.rest(),
            })
        }
    }

    /// `sensor_msgs/RegionOfInterest`.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
    pub struct RegionOfInterest {
        pub x_offset: u32,
        pub y_offset: u32,
        pub height: u32,
        pub width: u32,
        pub do_rectify: bool,
    }

    /// `sensor_msgs/CameraInfo` (ROS 1 spells the matrices `D`, `K`, `R`, `P`).
    #[derive(Debug, Clone, PartialEq)]
    pub struct CameraInfo<'a> {
        pub header: Header<'a>,
        pub height: u32,
        pub width: u32,
        pub distortion_model: &'a str,
        pub d: Vec<f64>,
        pub k: [f64; 9],
        pub r: [f64; 9],
        pub p: [f64; 12],
        pub binning_x: u32,
        pub binning_y: u32,
        pub roi: RegionOfInterest,
    }
    ros1_type!(CameraInfo<'_>, "sensor_msgs/CameraInfo", "c9a58c1b0b154e0e6da7578cb991d214");

    impl<'a> CameraInfo<'a> {
        pub fn decode(b: &'a [u8]) -> Result<CameraInfo<'a>, DecodeError> {
            Reader::whole(b, |r| {
                Ok(CameraInfo {
                    header: Header::read(r)?,
                    height: r.u32("height")?,
                    width: r.u32("width")?,
                    distortion_model: r.string("distortion_model")?,
                    d: r.f64_seq("D")?,
                    k: r.f64_fixed("K")?,
                    r: r.f64_fixed("R")?,
                    p: r.f64_fixed("P")?,
                    binning_x: r.u32("binning_x")?,
                    binning_y: r.u32("binning_y")?,
                    roi: RegionOfInterest {
                        x_offset: r.u32("roi.x_offset")?,
                        y_offset: r.u32("roi.y_offset")?,
                        height: r.u32("roi.height")?,
                        width: r.u32("roi.width")?,
                        do_rectify: r.bool("roi.do_rectify")?,
                    },
                })
            })
        }
    }

    /// `diagnostic_msgs/KeyValue`.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub struct KeyValue<'a> {
        pub key: &'a str,
        pub value: &'a str,
    }
    ros1_type!(KeyValue<'_>, "diagnostic_msgs/KeyValue", "cf57fdc6617a881a88c16e768132149c");

    impl<'a> KeyValue<'a> {
        pub fn decode(b: &'a [u8]) -> Result<KeyValue<'a>, DecodeError> {
            Reader::whole(b, |r| {
                Ok(KeyValue { key: r.string("key")?, value: r.string("value")? })
            })
        }
    }

    /// `geometry_msgs/Vector3`.
    #[derive(Debug, Clone, Copy, PartialEq, Default)]
    pub struct Vector3 {
        pub x: f64,
        pub y: f64,
        pub z: f64,
    }

    impl Vector3 {
        pub fn read(r: &mut Reader<'_>, what: &'static str) -> Result<Vector3, DecodeError> {
            Ok(Vector3 { x: r.f64(what)?, y: r.f64(what)?, z: r.f64(what)? })
        }
    }

    /// `geometry_msgs/Quaternion`.
    #[derive(Debug, Clone, Copy, PartialEq)]
    pub struct Quaternion {
        pub x: f64,
        pub y: f64,
        pub z: f64,
        pub w: f64,
    }

    /// `geometry_msgs/Transform`.
    #[derive(Debug, Clone, Copy, PartialEq)]
    pub struct Transform {
        pub translation: Vector3,
        pub rotation: Quaternion,
    }
    ros1_type!(Transform, "geometry_msgs/Transform", "ac9eff44abf714214112b05d54a3cf9b");

    impl Transform {
        pub fn decode(b: &[u8]) -> Result<Transform, DecodeError> {
            Reader::whole(b, |r| {
                let translation = Vector3::read(r, "translation")?;
                Ok(Transform { translation, rotation: Quaternion { x: r.f64("rotation")?, y: r.f64("rotation")?, z: r.f64("rotation")?, w: r.f64("rotation")? } })
            })
        }
    }

    /// `geometry_msgs/Twist` and `geometry_msgs/Accel` (the same layout: linear, angular).
    #[derive(Debug, Clone, Copy, PartialEq, Default)]
    pub struct Twist {
        pub linear: Vector3,
        pub angular: Vector3,
    }
    ros1_type!(Twist, "geometry_msgs/Twist", "9f195f881246fdfa2798d1d3eebca84a");

    /// `geometry_msgs/Accel`.
    #[derive(Debug, Clone, Copy, PartialEq, Default)]
    pub struct Accel(pub Twist);
    ros1_type!(Accel, "geometry_msgs/Accel", "9f195f881246fdfa2798d1d3eebca84a");

    impl Twist {
        pub fn decode(b: &[u8]) -> Result<Twist, DecodeError> {
            Reader::whole(b, |r| {
                Ok(Twist { linear: Vector3::read(r, "linear")?, angular: Vector3::read(r, "angular")? })
            })
        }
    }

    impl Quaternion {
        pub fn read(r: &mut Reader<'_>, what: &'static str) -> Result<Quaternion, DecodeError> {
            Ok(Quaternion { x: r.f64(what)?, y: r.f64(what)?, z: r.f64(what)?, w: r.f64(what)? })
        }
    }

    /// `sensor_msgs/Imu`. Covariances are row-major; a first element of -1 means "not
    /// provided", all zeros "unknown" (the message's own comments).
    #[derive(Debug, Clone, PartialEq)]
    pub struct Imu<'a> {
        pub header: Header<'a>,
        pub orientation: Quaternion,
        pub orientation_covariance: [f64; 9],
        pub angular_velocity: Vector3,
        pub angular_velocity_covariance: [f64; 9],
        pub linear_acceleration: Vector3,
        pub linear_acceleration_covariance: [f64; 9],
    }
    ros1_type!(Imu<'_>, "sensor_msgs/Imu", "6a62c6daae103f4ff57a132d6f95cec2");

    impl<'a> Imu<'a> {
        pub fn decode(b: &'a [u8]) -> Result<Imu<'a>, DecodeError> {
            Reader::whole(b, |r| {
                Ok(Imu {
                    header: Header::read(r)?,
                    orientation: Quaternion::read(r, "orientation")?,
                    orientation_covariance: r.f64_fixed("orientation_covariance")?,
                    angular_velocity: Vector3::read(r, "angular_velocity")?,
                    angular_velocity_covariance: r.f64_fixed("angular_velocity_covariance")?,
                    linear_acceleration: Vector3::read(r, "linear_acceleration")?,
                    linear_acceleration_covariance: r.f64_fixed("linear_acceleration_covariance")?,
                })
            })
        }
    }

    /// `sensor_msgs/NavSatFix` (its `NavSatStatus` inline: `status`, `service`).
    #[derive(Debug, Clone, PartialEq)]
    pub struct NavSatFix<'a> {
        pub header: Header<'a>,
        /// -1 no fix, 0 fix, 1 SBAS, 2 GBAS (RTK).
        pub status: i8,
        pub service: u16,
        pub latitude: f64,
        pub longitude: f64,
        pub altitude: f64,
        pub position_covariance: [f64; 9],
        /// 0 unknown, 1 approximated, 2 diagonal known, 3 known.
        pub position_covariance_type: u8,
    }
    ros1_type!(NavSatFix<'_>, "sensor_msgs/NavSatFix", "2d3a8cd499b9b4a0249fb98fd05cfa48");

    impl<'a> NavSatFix<'a> {
        pub fn decode(b: &'a [u8]) -> Result<NavSatFix<'a>, DecodeError> {
            Reader::whole(b, |r| {
                Ok(NavSatFix {
                    header: Header::read(r)?,
                    status: r.u8("status.status")? as i8,
                    service: r.u16("status.service")?,
                    latitude: r.f64("latitude")?,
                    longitude: r.f64("longitude")?,
                    altitude: r.f64("altitude")?,
                    position_covariance: r.f64_fixed("position_covariance")?,
                    position_covariance_type: r.u8("position_covariance_type")?,
                })
            })
        }
    }

    /// `nav_msgs/Odometry`: the pose of `child_frame_id` in `header.frame_id`, the twist in
    /// `child_frame_id`; covariances row-major 6x6 over (x, y, z, rot x, rot y, rot z).
    #[derive(Debug, Clone, PartialEq)]
    pub struct Odometry<'a> {
        pub header: Header<'a>,
        pub child_frame_id: &'a str,
        pub position: Vector3,
        pub orientation: Quaternion,
        pub pose_covariance: [f64; 36],
        pub twist: Twist,
        pub twist_covariance: [f64; 36],
    }
    ros1_type!(Odometry<'_>, "nav_msgs/Odometry", "cd5e73d190d741a2f92e81eda573aca7");

    impl<'a> Odometry<'a> {
        pub fn decode(b: &'a [u8]) -> Result<Odometry<'a>, DecodeError> {
            Reader::whole(b, |r| {
                Ok(Odometry {
                    header: Header::read(r)?,
                    child_frame_id: r.string("child_frame_id")?,
                    position: Vector3::read(r, "pose.position")?,
                    orientation: Quaternion::read(r, "pose.orientation")?,
                    pose_covariance: r.f64_fixed("pose.covariance")?,
                    twist: Twist { linear: Vector3::read(r, "twist.linear")?, angular: Vector3::read(r, "twist.angular")? },
                    twist_covariance: r.f64_fixed("twist.covariance")?,
                })
            })
        }
    }

    /// `geometry_msgs/TransformStamped`: the pose of `child_frame_id` in `header.frame_id`.
    #[derive(Debug, Clone, PartialEq)]
    pub struct TransformStamped<'a> {
        pub header: Header<'a>,
        pub child_frame_id: &'a str,
        pub transform: Transform,
    }

    /// `tf2_msgs/TFMessage` (`/tf_static`, `/tf`); ROS 1's older `tf/tfMessage` has the same
    /// definition and MD5.
    #[derive(Debug, Clone, PartialEq)]
    pub struct TfMessage<'a> {
        pub transforms: Vec<TransformStamped<'a>>,
    }
    ros1_type!(TfMessage<'_>, "tf2_msgs/TFMessage", "94810edda583a504dfda3829e70d7eec");

    impl<'a> TfMessage<'a> {
        /// The older name of the same definition.
        pub const TF_DATATYPE: &'static str = "tf/tfMessage";

        pub fn decode(b: &'a [u8]) -> Result<TfMessage<'a>, DecodeError> {
            Reader::whole(b, |r| {
                // Each element is at least a header and a transform: the count is checked
                // against the bytes left before anything is allocated.
                let n = r.count(4 + 8 + 4 + 4 + 56, "transforms")?;
                let mut transforms = Vec::with_capacity(n);
                for _ in 0..n {
                    let header = Header::read(r)?;
                    let child_frame_id = r.string("child_frame_id")?;
                    let translation = Vector3::read(r, "transform.translation")?;
                    let rotation = Quaternion::read(r, "transform.rotation")?;
                    transforms.push(TransformStamped { header, child_frame_id, transform: Transform { translation, rotation } });
                }
                Ok(TfMessage { transforms })
            })
        }
    }

    /// A `std_msgs` message of one `data` field.
    macro_rules! data_msg {
        ($doc:literal, $t:ident, $name:literal, $md5:literal, $out:ty, $read:ident) => {
            #[doc = $doc]
            pub struct $t;
            ros1_type!($t, $name, $md5);
            impl $t {
                pub fn decode(b: &[u8]) -> Result<$out, DecodeError> {
                    Reader::whole(b, |r| r.$read("data"))
                }
            }
        };
    }

    data_msg!("`std_msgs/UInt32`.", UInt32, "std_msgs/UInt32", "304a39449588c7f8ce2df6e8001c5fce", u32, u32);
    data_msg!("`std_msgs/Float32`.", Float32, "std_msgs/Float32", "73fcbf46b49191e672908e50842a83d4", f32, f32);
    data_msg!("`std_msgs/String`.", RosString, "std_msgs/String", "992ce8a1687cec8c8bd883ec73ca41d1", &str, string);
}

#[cfg(test)]
mod tests {
    use super::msgs::*;
    use super::*;

    fn string(s: &str) -> Vec<u8> {
        let mut v = (s.len() as u32).to_le_bytes().to_vec();
        v.extend_from_slice(s.as_bytes());
        v
    }

    #[test]
    fn an_image_decodes_with_what_follows_its_fields() {
        let mut b = 169u32.to_le_bytes().to_vec();
        b.extend_from_slice(&360u32.to_le_bytes());
        b.extend_from_slice(&815_089_000u32.to_le_bytes());
        b.extend(string("0"));
        b.extend_from_slice(&2u32.to_le_bytes());
        b.extend_from_slice(&3u32.to_le_bytes());
        b.extend(string("mono16"));
        b.push(0);
        b.extend_from_slice(&6u32.to_le_bytes());
        b.extend_from_slice(&12u32.to_le_bytes());
        b.extend(0u8..12);
        b.extend_from_slice(&0.001f32.to_le_bytes());
        let img = Image::decode(&b).unwrap();
        assert_eq!((img.header.seq, img.header.stamp, img.header.frame_id), (169, Time { sec: 360, nsec: 815_089_000 }, "0"));
        assert_eq!((img.height, img.width, img.encoding, img.step), (2, 3, "mono16", 6));
        assert_eq!(img.data, (0u8..12).collect::<Vec<_>>().as_slice());
        assert_eq!(img.trailing, 0.001f32.to_le_bytes());
        // Cut inside the pixels: the error says which field and where.
        let cut = &b[..b.len() - 10];
        assert_eq!(Image::decode(cut), Err(DecodeError::Array { what: "data", at: 40, n: 12, size: 1, len: cut.len() }));
    }

    #[test]
    fn key_values_strings_and_scalars_decode_exactly() {
        let kv = [string("Serial Number"), string("728612070259")].concat();
        assert_eq!(KeyValue::decode(&kv).unwrap(), KeyValue { key: "Serial Number", value: "728612070259" });
        let mut long = kv.clone();
        long.push(0);
        assert_eq!(KeyValue::decode(&long), Err(DecodeError::Trailing { extra: 1 }));
        assert_eq!(UInt32::decode(&4u32.to_le_bytes()), Ok(4));
        assert_eq!(Float32::decode(&0.001f32.to_le_bytes()), Ok(0.001));
        assert_eq!(RosString::decode(&string("Depth Exposure (usec)")), Ok("Depth Exposure (usec)"));
        let mut bad = 2u32.to_le_bytes().to_vec();
        bad.extend_from_slice(&[0xff, 0xfe]);
        assert_eq!(RosString::decode(&bad), Err(DecodeError::Utf8 { what: "data", at: 4 }));
        // A length that cannot fit is refused before anything is allocated for it.
        let huge = u32::MAX.to_le_bytes();
        assert!(matches!(Reader::new(&huge).f64_seq("D"), Err(DecodeError::Array { n: u32::MAX, size: 8, .. })));
    }

    fn f64s(v: &[f64]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    fn header(seq: u32, frame: &str) -> Vec<u8> {
        [seq.to_le_bytes().to_vec(), 7u32.to_le_bytes().to_vec(), 500u32.to_le_bytes().to_vec(), string(frame)].concat()
    }

    /// Every standard message the importer reads: decoded field for field, and every cut of
    /// it an error (never a panic, never a short value).
    #[test]
    fn imu_fix_odometry_and_tf_decode_and_every_cut_is_an_error() {
        let cov9: Vec<f64> = (0..9).map(|i| i as f64 * 0.1).collect();
        let imu = [header(3, "imu_link"), f64s(&[0.0, 0.0, 0.0, 1.0]), f64s(&cov9), f64s(&[0.1, 0.2, 0.3]), f64s(&cov9), f64s(&[0.0, 9.8, 0.0]), f64s(&cov9)].concat();
        let d = Imu::decode(&imu).unwrap();
        assert_eq!((d.header.seq, d.header.stamp, d.header.frame_id, d.orientation.w, d.angular_velocity.z, d.linear_acceleration.y), (3, Time { sec: 7, nsec: 500 }, "imu_link", 1.0, 0.3, 9.8));
        assert_eq!(d.linear_acceleration_covariance[8], 0.8);
        let mut fix = header(4, "gps");
        fix.push(-1i8 as u8);
        fix.extend_from_slice(&1u16.to_le_bytes());
        fix.extend(f64s(&[42.3, -71.1, 7.3]));
        fix.extend(f64s(&cov9));
        fix.push(2);
        let f = NavSatFix::decode(&fix).unwrap();
        assert_eq!((f.status, f.service, f.latitude, f.longitude, f.altitude, f.position_covariance_type), (-1, 1, 42.3, -71.1, 7.3, 2));
        let cov36: Vec<f64> = (0..36).map(|i| i as f64).collect();
        let odom = [header(5, "odom"), string("base_link"), f64s(&[1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 1.0]), f64s(&cov36), f64s(&[0.5, 0.0, 0.0, 0.0, 0.0, 0.1]), f64s(&cov36)].concat();
        let o = Odometry::decode(&odom).unwrap();
        assert_eq!((o.child_frame_id, o.position.y, o.orientation.w, o.pose_covariance[35], o.twist.linear.x, o.twist.angular.z), ("base_link", 2.0, 1.0, 35.0, 0.5, 0.1));
        let tf = [2u32.to_le_bytes().to_vec(), header(0, "base_link"), string("imu_link"), f64s(&[0.1, 0.0, 0.2, 0.0, 0.0, 0.0, 1.0]), header(0, "base_link"), string("gps"), f64s(&[0.0, 0.0, 0.8, 0.0, 0.0, 0.0, 1.0])].concat();
        let t = TfMessage::decode(&tf).unwrap();
        assert_eq!(t.transforms.iter().map(|x| (x.child_frame_id, x.transform.translation.z)).collect::<Vec<_>>(), [("imu_link", 0.2), ("gps", 0.8)]);
        for cut in 0..imu.len() {
            assert!(Imu::decode(&imu[..cut]).is_err(), "imu cut at {cut}");
        }
        for cut in 0..fix.len() {
            assert!(NavSatFix::decode(&fix[..cut]).is_err(), "fix cut at {cut}");
        }
        for cut in 0..odom.len() {
            assert!(Odometry::decode(&odom[..cut]).is_err(), "odometry cut at {cut}");
        }
        for cut in 0..tf.len() {
            assert!(TfMessage::decode(&tf[..cut]).is_err(), "tf cut at {cut}");
        }
        // A transform count beyond what the bytes hold is refused before allocating.
        let mut huge = tf.clone();
        huge[..4].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(TfMessage::decode(&huge), Err(DecodeError::Array { what: "transforms", .. })));
    }

    #[test]
    fn transforms_and_twists_decode() {
        let v: Vec<u8> = [0.0143f64, 0.0006, 0.0006, -5.3e-5, 0.0064, 0.0051, 0.99996].iter().flat_map(|x| x.to_le_bytes()).collect();
        let t = Transform::decode(&v).unwrap();
        assert_eq!(t.translation, Vector3 { x: 0.0143, y: 0.0006, z: 0.0006 });
        assert_eq!(t.rotation.w, 0.99996);
        assert!(matches!(Transform::decode(&v[..50]), Err(DecodeError::Short { what: "rotation", at: 48, need: 8, len: 50 })));
        let tw: Vec<u8> = [0.3f64, -0.06, 0.015, 0.0, 0.0, 0.2].iter().flat_map(|x| x.to_le_bytes()).collect();
        assert_eq!(Twist::decode(&tw).unwrap().angular.z, 0.2);
    }
}
