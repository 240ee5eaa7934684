//! MTData2 payload: a sequence of `{u16 DataId, u8 size, data}` items.

use crate::ids::{CoordinateFrame, DataId, DataKind, Layout, Precision};
use serde::Serialize;

/// A decoding failure inside an MTData2 payload, with the byte offset within the payload.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MtData2Error {
    #[error("MTData2 item header truncated at payload offset {offset}: {available} of 3 bytes")]
    TruncatedHeader { offset: usize, available: usize },
    #[error("MTData2 item {id} at payload offset {offset} announces {announced} bytes, only {available} left")]
    TruncatedItem { id: DataId, offset: usize, announced: usize, available: usize },
    #[error("MTData2 item {id} ({kind}) at payload offset {offset} has {got} bytes, expected {expected}")]
    ItemSize { id: DataId, kind: &'static str, offset: usize, expected: usize, got: usize },
}

/// UtcTime item (xstimeinfo.h).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct UtcTime {
    pub nanoseconds: u32,
    pub year: u16,
    pub month: u8,
    pub day: u8,
    pub hour: u8,
    pub minute: u8,
    pub second: u8,
    /// bit0 UTC date valid, bit1 time of day valid, bit2 fully resolved.
    pub flags: u8,
}

/// Decoded value of one data item. Reals are widened to f64 whatever their wire precision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DataValue {
    Temperature(f64),
    UtcTime(UtcTime),
    PacketCounter(u16),
    Itow(u32),
    SampleTimeFine(u32),
    SampleTimeCoarse(u32),
    PacketCounter8(u8),
    SampleTime64(u64),
    /// w, x, y, z.
    Quaternion([f64; 4]),
    /// Indexed `[row][column]`; the wire order is column-major.
    RotationMatrix([[f64; 3]; 3]),
    /// Roll, pitch, yaw in degrees.
    EulerAngles([f64; 3]),
    BaroPressure(u32),
    DeltaV([f64; 3]),
    Acceleration([f64; 3]),
    FreeAcceleration([f64; 3]),
    AccelerationHr([f64; 3]),
    AltitudeEllipsoid(f64),
    PositionEcef([f64; 3]),
    LatLon([f64; 2]),
    RateOfTurn([f64; 3]),
    DeltaQ([f64; 4]),
    RateOfTurnHr([f64; 3]),
    MagneticField([f64; 3]),
    VelocityXyz([f64; 3]),
    StatusByte(u8),
    StatusWord(u32),
}

impl DataValue {
    pub fn kind(&self) -> DataKind {
        use DataValue as V;
        match self {
            V::Temperature(_) => DataKind::Temperature,
            V::UtcTime(_) => DataKind::UtcTime,
            V::PacketCounter(_) => DataKind::PacketCounter,
            V::Itow(_) => DataKind::Itow,
            V::SampleTimeFine(_) => DataKind::SampleTimeFine,
            V::SampleTimeCoarse(_) => DataKind::SampleTimeCoarse,
            V::PacketCounter8(_) => DataKind::PacketCounter8,
            V::SampleTime64(_) => DataKind::SampleTime64,
            V::Quaternion(_) => DataKind::Quaternion,
            V::RotationMatrix(_) => DataKind::RotationMatrix,
            V::EulerAngles(_) => DataKind::EulerAngles,
            V::BaroPressure(_) => DataKind::BaroPressure,
            V::DeltaV(_) => DataKind::DeltaV,
            V::Acceleration(_) => DataKind::Acceleration,
            V::FreeAcceleration(_) => DataKind::FreeAcceleration,
            V::AccelerationHr(_) => DataKind::AccelerationHr,
            V::AltitudeEllipsoid(_) => DataKind::AltitudeEllipsoid,
            V::PositionEcef(_) => DataKind::PositionEcef,
            V::LatLon(_) => DataKind::LatLon,
            V::RateOfTurn(_) => DataKind::RateOfTurn,
            V::DeltaQ(_) => DataKind::DeltaQ,
            V::RateOfTurnHr(_) => DataKind::RateOfTurnHr,
            V::MagneticField(_) => DataKind::MagneticField,
            V::VelocityXyz(_) => DataKind::VelocityXyz,
            V::StatusByte(_) => DataKind::StatusByte,
            V::StatusWord(_) => DataKind::StatusWord,
        }
    }

    /// The real values in wire order (empty for integer kinds).
    pub fn reals(&self) -> Vec<f64> {
        use DataValue as V;
        match *self {
            V::Temperature(v) | V::AltitudeEllipsoid(v) => vec![v],
            V::Quaternion(v) | V::DeltaQ(v) => v.to_vec(),
            V::RotationMatrix(m) => (0..3).flat_map(|col| (0..3).map(move |row| m[row][col])).collect(),
            V::EulerAngles(v)
            | V::DeltaV(v)
            | V::Acceleration(v)
            | V::FreeAcceleration(v)
            | V::AccelerationHr(v)
            | V::PositionEcef(v)
            | V::RateOfTurn(v)
            | V::RateOfTurnHr(v)
            | V::MagneticField(v)
            | V::VelocityXyz(v) => v.to_vec(),
            V::LatLon(v) => v.to_vec(),
            _ => Vec::new(),
        }
    }

    /// Build a value of a real-valued `kind` from reals in wire order; `None` for integer
    /// kinds or a wrong count.
    pub fn from_reals(kind: DataKind, r: &[f64]) -> Option<DataValue> {
        use DataValue as V;
        let n = match kind.layout() {
            Layout::Reals(n) => n,
            _ => return None,
        };
        if r.len() != n {
            return None;
        }
        let v3 = || [r[0], r[1], r[2]];
        Some(match kind {
            DataKind::Temperature => V::Temperature(r[0]),
            DataKind::AltitudeEllipsoid => V::AltitudeEllipsoid(r[0]),
            DataKind::Quaternion => V::Quaternion([r[0], r[1], r[2], r[3]]),
            DataKind::DeltaQ => V::DeltaQ([r[0], r[1], r[2], r[3]]),
            DataKind::RotationMatrix => {
                let mut m = [[0.0; 3]; 3];
                for col in 0..3 {
                    for row in 0..3 {
                        m[row][col] = r[col * 3 + row];
                    }
                }
                V::RotationMatrix(m)
            }
            DataKind::EulerAngles => V::EulerAngles(v3()),
            DataKind::DeltaV => V::DeltaV(v3()),
            DataKind::Acceleration => V::Acceleration(v3()),
            DataKind::FreeAcceleration => V::FreeAcceleration(v3()),
            DataKind::AccelerationHr => V::AccelerationHr(v3()),
            DataKind::PositionEcef => V::PositionEcef(v3()),
            DataKind::LatLon => V::LatLon([r[0], r[1]]),
            DataKind::RateOfTurn => V::RateOfTurn(v3()),
            DataKind::RateOfTurnHr => V::RateOfTurnHr(v3()),
            DataKind::MagneticField => V::MagneticField(v3()),
            DataKind::VelocityXyz => V::VelocityXyz(v3()),
            _ => return None,
        })
    }
}

/// One known data item.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DataItem {
    pub id: DataId,
    pub value: DataValue,
}

impl DataItem {
    /// Item for `value` with the given precision and frame (ignored where they do not apply).
    pub fn new(value: DataValue, precision: Precision, frame: CoordinateFrame) -> DataItem {
        DataItem { id: DataId::new(value.kind(), precision, frame), value }
    }

    pub fn kind(&self) -> DataKind {
        self.value.kind()
    }

    pub fn precision(&self) -> Option<Precision> {
        self.kind().has_precision().then(|| self.id.precision())
    }

    pub fn frame(&self) -> Option<CoordinateFrame> {
        if self.kind().has_frame() {
            self.id.frame()
        } else {
            None
        }
    }
}

/// An item whose identifier this crate does not decode; kept raw and counted.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UnknownItem {
    pub id: DataId,
    pub data: Vec<u8>,
}

/// A decoded MTData2 message.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MtData2 {
    pub items: Vec<DataItem>,
    pub unknown: Vec<UnknownItem>,
}

const TWO_POW_20: f64 = 1048576.0;
const TWO_POW_32: f64 = 4294967296.0;

/// Read one real of `precision` from the start of `b` (which holds at least its size).
pub fn read_real(precision: Precision, b: &[u8]) -> f64 {
    match precision {
        Precision::Float32 => f32::from_be_bytes([b[0], b[1], b[2], b[3]]) as f64,
        Precision::Float64 => f64::from_be_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
        Precision::Fp1220 => i32::from_be_bytes([b[0], b[1], b[2], b[3]]) as f64 / TWO_POW_20,
        Precision::Fp1632 => {
            // Fraction (u32) first, then the signed integer part (i16).
            let frac = u32::from_be_bytes([b[0], b[1], b[2], b[3]]) as i64;
            let int = i16::from_be_bytes([b[4], b[5]]) as i64;
            ((int << 32) | frac) as f64 / TWO_POW_32
        }
    }
}

/// Append one real in `precision`. Fixed-point values are rounded to the nearest step and
/// saturate at the format's range, which is what a quantising device does.
pub fn write_real(precision: Precision, v: f64, out: &mut Vec<u8>) {
    match precision {
        Precision::Float32 => out.extend_from_slice(&(v as f32).to_be_bytes()),
        Precision::Float64 => out.extend_from_slice(&v.to_be_bytes()),
        Precision::Fp1220 => {
            // `as` saturates and maps NaN to 0.
            let fixed = (v * TWO_POW_20).round() as i32;
            out.extend_from_slice(&fixed.to_be_bytes());
        }
        Precision::Fp1632 => {
            let fixed = ((v * TWO_POW_32).round() as i64).clamp(-(1i64 << 47), (1i64 << 47) - 1);
            out.extend_from_slice(&(fixed as u32).to_be_bytes());
            out.extend_from_slice(&((fixed >> 32) as i16).to_be_bytes());
        }
    }
}

/// The value `v` becomes after a trip through `precision` on the wire.
pub fn quantise(precision: Precision, v: f64) -> f64 {
    let mut b = Vec::with_capacity(8);
    write_real(precision, v, &mut b);
    read_real(precision, &b)
}

fn decode_item(id: DataId, kind: DataKind, data: &[u8]) -> DataValue {
    use DataValue as V;
    let be32 = |b: &[u8]| u32::from_be_bytes([b[0], b[1], b[2], b[3]]);
    match kind.layout() {
        Layout::Reals(n) => {
            let p = id.precision();
            let size = p.value_size();
            let mut r = [0.0f64; 9];
            for (i, slot) in r.iter_mut().enumerate().take(n) {
                *slot = read_real(p, &data[i * size..]);
            }
            DataValue::from_reals(kind, &r[..n]).expect("layout and kind agree")
        }
        Layout::U8 => match kind {
            DataKind::PacketCounter8 => V::PacketCounter8(data[0]),
            _ => V::StatusByte(data[0]),
        },
        Layout::U16 => V::PacketCounter(u16::from_be_bytes([data[0], data[1]])),
        Layout::U32 => {
            let v = be32(data);
            match kind {
                DataKind::Itow => V::Itow(v),
                DataKind::SampleTimeFine => V::SampleTimeFine(v),
                DataKind::SampleTimeCoarse => V::SampleTimeCoarse(v),
                DataKind::BaroPressure => V::BaroPressure(v),
                _ => V::StatusWord(v),
            }
        }
        Layout::U64 => V::SampleTime64(u64::from_be_bytes(data[..8].try_into().expect("8 bytes"))),
        Layout::UtcTime => V::UtcTime(UtcTime {
            nanoseconds: be32(data),
            year: u16::from_be_bytes([data[4], data[5]]),
            month: data[6],
            day: data[7],
            hour: data[8],
            minute: data[9],
            second: data[10],
            flags: data[11],
        }),
    }
}

impl MtData2 {
    /// Decode an MTData2 payload. Items of unknown type (or a reserved frame value) are kept
    /// in `unknown`; a malformed item fails the whole message, naming the item and offset.
    pub fn decode(payload: &[u8]) -> Result<MtData2, MtData2Error> {
        let mut out = MtData2 { items: Vec::with_capacity(10), unknown: Vec::new() };
        let mut offset = 0;
        while offset < payload.len() {
            let rest = &payload[offset..];
            if rest.len() < 3 {
                return Err(MtData2Error::TruncatedHeader { offset, available: rest.len() });
            }
            let id = DataId(u16::from_be_bytes([rest[0], rest[1]]));
            let size = rest[2] as usize;
            if rest.len() < 3 + size {
                return Err(MtData2Error::TruncatedItem { id, offset, announced: size, available: rest.len() - 3 });
            }
            let data = &rest[3..3 + size];
            let known = id.kind().filter(|k| !k.has_frame() || id.frame().is_some());
            match known {
                Some(kind) => {
                    let expected = kind.payload_size(id.precision());
                    if size != expected {
                        return Err(MtData2Error::ItemSize { id, kind: kind.name(), offset, expected, got: size });
                    }
                    out.items.push(DataItem { id, value: decode_item(id, kind, data) });
                }
                None => out.unknown.push(UnknownItem { id, data: data.to_vec() }),
            }
            offset += 3 + size;
        }
        Ok(out)
    }

    /// Append the payload bytes (items in order, then unknown items).
    pub fn encode_into(&self, out: &mut Vec<u8>) {
        for item in &self.items {
            encode_item(item, out);
        }
        for u in &self.unknown {
            out.extend_from_slice(&u.id.0.to_be_bytes());
            out.push(u.data.len().min(255) as u8);
            out.extend_from_slice(&u.data[..u.data.len().min(255)]);
        }
    }

    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.items.len() * 16);
        self.encode_into(&mut out);
        out
    }

    pub fn get(&self, kind: DataKind) -> Option<&DataItem> {
        self.items.iter().find(|i| i.kind() == kind)
    }

    pub fn packet_counter(&self) -> Option<u16> {
        self.items.iter().find_map(|i| match i.value {
            DataValue::PacketCounter(v) => Some(v),
            _ => None,
        })
    }

    pub fn sample_time_fine(&self) -> Option<u32> {
        self.items.iter().find_map(|i| match i.value {
            DataValue::SampleTimeFine(v) => Some(v),
            _ => None,
        })
    }

    /// The IMU quantities as plain SI values (the MTi already reports SI units).
    pub fn to_imu_reading(&self) -> ImuReading {
        let mut r = ImuReading::default();
        for item in &self.items {
            match item.value {
                DataValue::PacketCounter(v) => r.packet_counter = Some(v),
                DataValue::SampleTimeFine(v) => r.sample_time_fine = Some(v),
                DataValue::Quaternion(q) => {
                    r.quaternion_wxyz = Some(q);
                    r.frame = r.frame.or(item.frame());
                }
                DataValue::Acceleration(a) => {
                    r.acceleration_mps2 = Some(a);
                    r.frame = r.frame.or(item.frame());
                }
                DataValue::AccelerationHr(a) => r.acceleration_hr_mps2 = Some(a),
                DataValue::RateOfTurn(w) => {
                    r.rate_of_turn_radps = Some(w);
                    r.frame = r.frame.or(item.frame());
                }
                DataValue::RateOfTurnHr(w) => r.rate_of_turn_hr_radps = Some(w),
                DataValue::MagneticField(m) => r.magnetic_field_au = Some(m),
                DataValue::Temperature(t) => r.temperature_c = Some(t),
                DataValue::StatusWord(s) => r.status_word = Some(s),
                DataValue::StatusByte(s) => r.status_word = r.status_word.or(Some(s as u32)),
                _ => {}
            }
        }
        r
    }
}

/// Append one item (header and data).
pub fn encode_item(item: &DataItem, out: &mut Vec<u8>) {
    use DataValue as V;
    let kind = item.kind();
    let precision = item.id.precision();
    out.extend_from_slice(&item.id.0.to_be_bytes());
    out.push(kind.payload_size(precision) as u8);
    match item.value {
        V::PacketCounter(v) => out.extend_from_slice(&v.to_be_bytes()),
        V::Itow(v) | V::SampleTimeFine(v) | V::SampleTimeCoarse(v) | V::BaroPressure(v) | V::StatusWord(v) => {
            out.extend_from_slice(&v.to_be_bytes())
        }
        V::PacketCounter8(v) | V::StatusByte(v) => out.push(v),
        V::SampleTime64(v) => out.extend_from_slice(&v.to_be_bytes()),
        V::UtcTime(t) => {
            out.extend_from_slice(&t.nanoseconds.to_be_bytes());
            out.extend_from_slice(&t.year.to_be_bytes());
            out.extend_from_slice(&[t.month, t.day, t.hour, t.minute, t.second, t.flags]);
        }
        _ => {
            for v in item.value.reals() {
                write_real(precision, v, out);
            }
        }
    }
}

/// IMU quantities of one MTData2 packet in SI units; `None` where the packet lacks the item.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct ImuReading {
    pub packet_counter: Option<u16>,
    /// Device time in 10 kHz ticks (wraps at 2^32).
    pub sample_time_fine: Option<u32>,
    pub quaternion_wxyz: Option<[f64; 4]>,
    /// Specific force, m/s^2.
    pub acceleration_mps2: Option<[f64; 3]>,
    pub rate_of_turn_radps: Option<[f64; 3]>,
    pub acceleration_hr_mps2: Option<[f64; 3]>,
    pub rate_of_turn_hr_radps: Option<[f64; 3]>,
    /// Arbitrary units normalised to the field at calibration, as Xsens reports it.
    pub magnetic_field_au: Option<[f64; 3]>,
    pub temperature_c: Option<f64>,
    pub status_word: Option<u32>,
    /// Frame of the orientation / acceleration / rate values.
    pub frame: Option<CoordinateFrame>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Expected wire bytes of a real, built from the reference's formulas, independently of
    /// `write_real`.
    fn spec_bytes(p: Precision, v: f64) -> Vec<u8> {
        match p {
            Precision::Float32 => (v as f32).to_bits().to_be_bytes().to_vec(),
            Precision::Float64 => v.to_bits().to_be_bytes().to_vec(),
            Precision::Fp1220 => ((v * 2f64.powi(20)).round() as i64 as u32).to_be_bytes().to_vec(),
            Precision::Fp1632 => {
                let fixed = (v * 2f64.powi(32)).round() as i64;
                let frac = (fixed & 0xFFFF_FFFF) as u32;
                let int = (fixed >> 32) as i16;
                let mut b = frac.to_be_bytes().to_vec();
                b.extend(int.to_be_bytes());
                b
            }
        }
    }

    #[test]
    fn fixed_point_vectors() {
        // Hand-computed: 1.5 in fp12.20 = 0x00180000; -1.0 = 0xFFF00000.
        assert_eq!(read_real(Precision::Fp1220, &[0x00, 0x18, 0x00, 0x00]), 1.5);
        assert_eq!(read_real(Precision::Fp1220, &[0xFF, 0xF0, 0x00, 0x00]), -1.0);
        // fp16.32: fraction first. 1.5 -> frac 0x80000000, int 0x0001.
        assert_eq!(read_real(Precision::Fp1632, &[0x80, 0, 0, 0, 0x00, 0x01]), 1.5);
        // -0.25 -> fixed = -2^30 -> frac 0xC0000000, int 0xFFFF.
        assert_eq!(read_real(Precision::Fp1632, &[0xC0, 0, 0, 0, 0xFF, 0xFF]), -0.25);
        // 9.81 in fp16.32 to within a step.
        let b = spec_bytes(Precision::Fp1632, 9.81);
        assert!((read_real(Precision::Fp1632, &b) - 9.81).abs() < 1.0 / 2f64.powi(32));
        // Saturation instead of wrap-around.
        assert_eq!(quantise(Precision::Fp1220, 1e6), i32::MAX as f64 / 2f64.powi(20));
        assert_eq!(quantise(Precision::Fp1220, -1e6), -2048.0);
        assert_eq!(quantise(Precision::Fp1632, -1e9), -32768.0);
    }

    /// Sample value per kind, in wire order.
    fn sample_reals(kind: DataKind) -> Vec<f64> {
        match kind.layout() {
            Layout::Reals(n) => (0..n).map(|i| (i as f64 + 1.0) * -0.731 + 0.0625 * (kind.type_id() >> 8) as f64).collect(),
            _ => vec![],
        }
    }

    #[test]
    fn every_real_kind_every_precision_and_frame_decodes_spec_bytes() {
        for &kind in DataKind::ALL {
            let Layout::Reals(n) = kind.layout() else { continue };
            for p in Precision::ALL {
                let frames: &[CoordinateFrame] =
                    if kind.has_frame() { &CoordinateFrame::ALL } else { &[CoordinateFrame::Enu] };
                for &frame in frames {
                    let reals = sample_reals(kind);
                    let id = kind.type_id() | p as u16 | if kind.has_frame() { frame.bits() } else { 0 };
                    let mut payload = id.to_be_bytes().to_vec();
                    payload.push((n * p.value_size()) as u8);
                    for &v in &reals {
                        payload.extend(spec_bytes(p, v));
                    }
                    let msg = MtData2::decode(&payload).unwrap_or_else(|e| panic!("{kind:?} {p:?}: {e}"));
                    assert_eq!(msg.items.len(), 1);
                    let item = msg.items[0];
                    assert_eq!(item.kind(), kind);
                    assert_eq!(item.precision(), Some(p));
                    assert_eq!(item.frame(), kind.has_frame().then_some(frame));
                    let step = match p {
                        Precision::Float32 => 1e-6,
                        Precision::Fp1220 => 1.0 / 2f64.powi(20),
                        Precision::Fp1632 => 1.0 / 2f64.powi(32),
                        Precision::Float64 => 0.0,
                    };
                    for (got, want) in item.value.reals().iter().zip(&reals) {
                        assert!((got - want).abs() <= step, "{kind:?} {p:?}: {got} vs {want}");
                    }
                    // Our encoder produces the very same bytes.
                    let mut re = Vec::new();
                    encode_item(&item, &mut re);
                    assert_eq!(re, payload, "{kind:?} {p:?} {frame:?}");
                }
            }
        }
    }

    #[test]
    fn integer_and_time_kinds() {
        let payload: Vec<u8> = [
            &[0x10, 0x20, 2, 0xBE, 0xC2][..],                       // PacketCounter 48834
            &[0x10, 0x60, 4, 0x00, 0x01, 0xE2, 0x40],               // SampleTimeFine 123456
            &[0x10, 0x70, 4, 0x00, 0x00, 0x00, 0x0C],               // SampleTimeCoarse 12
            &[0x10, 0x30, 4, 0x1D, 0xCD, 0x65, 0x00],               // Itow 500000000
            &[0x10, 0x90, 1, 0x07],                                 // PacketCounter8
            &[0x10, 0xA0, 8, 0, 0, 0, 1, 0, 0, 0, 2],               // SampleTime64
            &[0x30, 0x10, 4, 0x00, 0x01, 0x8B, 0xCD],               // BaroPressure 101325 Pa
            &[0xE0, 0x10, 1, 0x03],                                 // StatusByte
            &[0xE0, 0x20, 4, 0x00, 0x40, 0x00, 0x83],               // StatusWord
            // UtcTime 2021-05-13 12:05:37.450 flags 7 (the reference's example).
            &[0x10, 0x10, 12, 0x1A, 0xD2, 0x74, 0x80, 0x07, 0xE5, 5, 13, 12, 5, 37, 7],
        ]
        .concat();
        let msg = MtData2::decode(&payload).unwrap();
        use DataValue as V;
        let values: Vec<DataValue> = msg.items.iter().map(|i| i.value).collect();
        assert_eq!(
            values,
            vec![
                V::PacketCounter(48834),
                V::SampleTimeFine(123456),
                V::SampleTimeCoarse(12),
                V::Itow(500_000_000),
                V::PacketCounter8(7),
                V::SampleTime64((1u64 << 32) | 2),
                V::BaroPressure(101325),
                V::StatusByte(3),
                V::StatusWord(0x0040_0083),
                V::UtcTime(UtcTime {
                    nanoseconds: 450_000_000,
                    year: 2021,
                    month: 5,
                    day: 13,
                    hour: 12,
                    minute: 5,
                    second: 37,
                    flags: 7
                }),
            ]
        );
        assert_eq!(msg.encode(), payload);
        assert_eq!(msg.packet_counter(), Some(48834));
        assert_eq!(msg.sample_time_fine(), Some(123456));
    }

    #[test]
    fn rotation_matrix_is_column_major_on_the_wire() {
        let wire: Vec<f64> = (1..=9).map(|v| v as f64).collect();
        let mut payload = vec![0x20, 0x23, 72];
        for v in &wire {
            payload.extend(v.to_be_bytes());
        }
        let msg = MtData2::decode(&payload).unwrap();
        let DataValue::RotationMatrix(m) = msg.items[0].value else { panic!() };
        // First three wire values are the first column.
        assert_eq!(m[0], [1.0, 4.0, 7.0]);
        assert_eq!([m[0][0], m[1][0], m[2][0]], [1.0, 2.0, 3.0]);
    }

    #[test]
    fn unknown_and_reserved_frame_ids_are_skipped_and_kept() {
        let mut payload = vec![0x70, 0x10, 3, 1, 2, 3]; // GnssPvtData: not decoded
        payload.extend([0x20, 0x1C, 16]); // quaternion with the reserved frame value 0xC
        payload.extend([0u8; 16]);
        payload.extend([0x10, 0x20, 2, 0, 5]);
        let msg = MtData2::decode(&payload).unwrap();
        assert_eq!(msg.unknown.len(), 2);
        assert_eq!(msg.unknown[0], UnknownItem { id: DataId(0x7010), data: vec![1, 2, 3] });
        assert_eq!(msg.packet_counter(), Some(5));
    }

    #[test]
    fn malformed_items_are_named() {
        assert_eq!(
            MtData2::decode(&[0x10, 0x20, 2, 0]).unwrap_err(),
            MtData2Error::TruncatedItem { id: DataId(0x1020), offset: 0, announced: 2, available: 1 }
        );
        assert_eq!(
            MtData2::decode(&[0x10, 0x20, 2, 0, 1, 0x40]).unwrap_err(),
            MtData2Error::TruncatedHeader { offset: 5, available: 1 }
        );
        // fp16.32 acceleration sized as xsens-mti would (8 bytes per value) is rejected.
        let mut bad = vec![0x40, 0x22, 24];
        bad.extend([0u8; 24]);
        let err = MtData2::decode(&bad).unwrap_err();
        assert_eq!(err, MtData2Error::ItemSize { id: DataId(0x4022), kind: "acceleration", offset: 0, expected: 18, got: 24 });
        assert!(err.to_string().contains("0x4022"));
    }

    fn value_strategy() -> impl Strategy<Value = DataItem> {
        let kinds = DataKind::ALL.to_vec();
        (prop::sample::select(kinds), prop::sample::select(Precision::ALL.to_vec()),
         prop::sample::select(CoordinateFrame::ALL.to_vec()), prop::collection::vec(-2000.0f64..2000.0, 9), any::<u64>())
            .prop_map(|(kind, p, f, reals, int)| {
                use DataValue as V;
                let value = match kind.layout() {
                    Layout::Reals(n) => DataValue::from_reals(kind, &reals[..n]).unwrap(),
                    _ => match kind {
                        DataKind::PacketCounter => V::PacketCounter(int as u16),
                        DataKind::PacketCounter8 => V::PacketCounter8(int as u8),
                        DataKind::StatusByte => V::StatusByte(int as u8),
                        DataKind::SampleTime64 => V::SampleTime64(int),
                        DataKind::Itow => V::Itow(int as u32),
                        DataKind::SampleTimeFine => V::SampleTimeFine(int as u32),
                        DataKind::SampleTimeCoarse => V::SampleTimeCoarse(int as u32),
                        DataKind::BaroPressure => V::BaroPressure(int as u32),
                        DataKind::StatusWord => V::StatusWord(int as u32),
                        _ => V::UtcTime(UtcTime { nanoseconds: int as u32, year: (int >> 32) as u16, month: 1, day: 2, hour: 3, minute: 4, second: 5, flags: 7 }),
                    },
                };
                DataItem::new(value, p, f)
            })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]

        /// encode -> decode gives the quantised values back exactly, and re-encoding is stable.
        #[test]
        fn items_round_trip(items in prop::collection::vec(value_strategy(), 0..12)) {
            let msg = MtData2 { items: items.clone(), unknown: vec![] };
            let bytes = msg.encode();
            let back = MtData2::decode(&bytes).unwrap();
            prop_assert_eq!(back.items.len(), items.len());
            for (b, a) in back.items.iter().zip(&items) {
                prop_assert_eq!(b.id, a.id);
                let p = a.id.precision();
                let want: Vec<f64> = a.value.reals().iter().map(|&v| quantise(p, v)).collect();
                prop_assert_eq!(b.value.reals(), want);
            }
            prop_assert_eq!(back.encode(), bytes);
        }

        #[test]
        fn arbitrary_payload_never_panics(data in prop::collection::vec(any::<u8>(), 0..300)) {
            let _ = MtData2::decode(&data);
        }

        #[test]
        fn fixed_point_matches_formula(v in -2000.0f64..2000.0) {
            for p in Precision::ALL {
                let mut b = Vec::new();
                write_real(p, v, &mut b);
                prop_assert_eq!(&b, &spec_bytes(p, v));
            }
        }
    }
}
