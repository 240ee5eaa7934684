//! Raw Xbus capture to JSON, one object per message (for `sensorbox decode --device mti300`).

use crate::frame::{Framer, FramerEvent};
use crate::ids::BaudRate;
use crate::message::{Message, OutputSetting};
use crate::mtdata2::{DataItem, DataValue, MtData2};
use serde::Serialize;
use serde_json::{json, Map, Value};

/// Totals of a decoded capture (printed on stderr by the CLI).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct CaptureSummary {
    /// Frames with a correct checksum.
    pub frames: u64,
    pub checksum_errors: u64,
    /// Bytes that belonged to no good frame (garbage, bad frames, a truncated tail).
    pub skipped_bytes: u64,
    /// Good frames whose payload did not decode (reported with an `error` field).
    pub malformed: u64,
    /// MTData2 items with identifiers this crate does not decode.
    pub unknown_items: u64,
    pub mtdata2: u64,
}

/// Streaming capture decoder, for captures too big to hold.
#[derive(Debug, Default)]
pub struct CaptureDecoder {
    framer: Framer,
    summary: CaptureSummary,
}

impl CaptureDecoder {
    pub fn new() -> Self {
        Self::default()
    }

    /// Decode what `bytes` completes; the objects of finished messages come back in order.
    pub fn push(&mut self, bytes: &[u8]) -> Vec<Value> {
        self.framer.push(bytes);
        let mut out = Vec::new();
        while let Some(ev) = self.framer.next() {
            if let FramerEvent::Frame(f) = ev {
                match Message::from_frame(&f) {
                    Ok(m) => {
                        if let Message::MtData2(d) = &m {
                            self.summary.mtdata2 += 1;
                            self.summary.unknown_items += d.unknown.len() as u64;
                        }
                        out.push(message_to_json(&m, f.offset));
                    }
                    Err(e) => {
                        self.summary.malformed += 1;
                        let name = Message::Other { mid: f.mid, payload: Vec::new() }.name();
                        let name = match f.mid {
                            crate::ids::mid::MT_DATA2 => "MTData2",
                            _ => name,
                        };
                        out.push(json!({
                            "msg": name, "mid": f.mid, "offset": f.offset,
                            "error": e.to_string(), "payload_hex": hex(&f.payload),
                        }));
                    }
                }
            }
        }
        out
    }

    /// End of capture: a trailing partial frame counts as skipped.
    pub fn finish(&mut self) -> CaptureSummary {
        self.framer.finish();
        self.summary()
    }

    pub fn summary(&self) -> CaptureSummary {
        let f = self.framer.stats();
        CaptureSummary { frames: f.frames, checksum_errors: f.checksum_errors, skipped_bytes: f.skipped_bytes, ..self.summary }
    }
}

/// Decode a whole capture.
pub fn decode_capture(bytes: &[u8]) -> (Vec<Value>, CaptureSummary) {
    let mut d = CaptureDecoder::new();
    let values = d.push(bytes);
    (values, d.finish())
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn settings_json(s: &[OutputSetting]) -> Value {
    Value::Array(
        s.iter()
            .map(|e| {
                json!({
                    "data_id": format!("{:#06x}", e.id.0),
                    "name": e.id.kind().map(|k| k.name()),
                    "frequency": e.frequency,
                })
            })
            .collect(),
    )
}

fn item_value(item: &DataItem) -> Value {
    use DataValue as V;
    match item.value {
        V::Temperature(v) | V::AltitudeEllipsoid(v) => json!(v),
        V::UtcTime(t) => serde_json::to_value(t).unwrap_or(Value::Null),
        V::PacketCounter(v) => json!(v),
        V::PacketCounter8(v) | V::StatusByte(v) => json!(v),
        V::Itow(v) | V::SampleTimeFine(v) | V::SampleTimeCoarse(v) | V::BaroPressure(v) | V::StatusWord(v) => json!(v),
        V::SampleTime64(v) => json!(v),
        V::RotationMatrix(m) => json!(m),
        _ => json!(item.value.reals()),
    }
}

/// Frame or precision of the items that have one: a string when they agree, else per item.
fn shared_attribute(items: &[(&'static str, &'static str)], key: &str, obj: &mut Map<String, Value>) {
    let Some(first) = items.first() else { return };
    if items.iter().all(|(_, v)| *v == first.1) {
        obj.insert(key.to_string(), json!(first.1));
    } else {
        let per: Map<String, Value> = items.iter().map(|(k, v)| (k.to_string(), json!(v))).collect();
        obj.insert(key.to_string(), Value::Object(per));
    }
}

fn mtdata2_json(d: &MtData2, obj: &mut Map<String, Value>) {
    let mut frames = Vec::new();
    let mut precisions = Vec::new();
    for item in &d.items {
        let name = item.kind().name();
        obj.insert(name.to_string(), item_value(item));
        if let Some(f) = item.frame() {
            frames.push((name, f.name()));
        }
        if let Some(p) = item.precision() {
            precisions.push((name, p.name()));
        }
    }
    shared_attribute(&frames, "frame", obj);
    shared_attribute(&precisions, "precision", obj);
    if !d.unknown.is_empty() {
        let unknown: Vec<Value> = d
            .unknown
            .iter()
            .map(|u| json!({"data_id": format!("{:#06x}", u.id.0), "len": u.data.len(), "hex": hex(&u.data)}))
            .collect();
        obj.insert("unknown_items".into(), Value::Array(unknown));
    }
}

/// JSON object for one message: `msg` names it, `offset` is its place in the capture.
pub fn message_to_json(m: &Message, offset: u64) -> Value {
    use Message as M;
    let mut obj = Map::new();
    obj.insert("msg".into(), json!(m.name()));
    obj.insert("offset".into(), json!(offset));
    match m {
        M::DeviceId(id) => {
            obj.insert("device_id".into(), json!(format!("{id:08X}")));
        }
        M::ProductCode(s) => {
            obj.insert("product_code".into(), json!(s));
        }
        M::FirmwareRev(f) => {
            obj.insert("firmware".into(), json!(f.to_string()));
            obj.insert("major".into(), json!(f.major));
            obj.insert("minor".into(), json!(f.minor));
            obj.insert("revision".into(), json!(f.revision));
        }
        M::HardwareVersion { major, minor } => {
            obj.insert("hardware_version".into(), json!(format!("{major}.{minor}")));
        }
        M::SetBaudrate(code) | M::BaudrateAck(Some(code)) => {
            obj.insert("baud_code".into(), json!(code));
            obj.insert("baud_rate".into(), json!(BaudRate::from_code(*code).map(|b| b.bps())));
        }
        M::SetOutputConfiguration(s) | M::OutputConfiguration(s) => {
            obj.insert("outputs".into(), settings_json(s));
        }
        M::Error { code, extra } => {
            obj.insert("code".into(), json!(code.0));
            obj.insert("name".into(), json!(code.name()));
            obj.insert("description".into(), json!(code.description()));
            if !extra.is_empty() {
                obj.insert("extra_hex".into(), json!(hex(extra)));
            }
        }
        M::Warning(p) => {
            obj.insert("payload_hex".into(), json!(hex(p)));
        }
        M::Other { mid, payload } => {
            obj.insert("mid".into(), json!(mid));
            obj.insert("payload_hex".into(), json!(hex(payload)));
        }
        M::MtData2(d) => mtdata2_json(d, &mut obj),
        _ => {}
    }
    Value::Object(obj)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ids::{CoordinateFrame, Precision};
    use crate::message::DeviceErrorCode;

    #[test]
    fn capture_with_dialogue_data_error_and_garbage() {
        let mut cap = Vec::new();
        Message::DeviceId(0x0370_1A2B).encode_into(&mut cap);
        cap.extend([0x00, 0x13, 0x37]);
        let data = MtData2 {
            items: vec![
                DataItem::new(DataValue::PacketCounter(7), Precision::Float32, CoordinateFrame::Enu),
                DataItem::new(DataValue::SampleTimeFine(1234), Precision::Float32, CoordinateFrame::Enu),
                DataItem::new(DataValue::Quaternion([1.0, 0.0, 0.0, 0.0]), Precision::Float32, CoordinateFrame::Ned),
                DataItem::new(DataValue::Acceleration([0.0, 0.5, 9.75]), Precision::Fp1220, CoordinateFrame::Ned),
                DataItem::new(DataValue::StatusWord(3), Precision::Float32, CoordinateFrame::Enu),
            ],
            unknown: vec![crate::mtdata2::UnknownItem { id: crate::DataId(0x7010), data: vec![1, 2] }],
        };
        Message::MtData2(data).encode_into(&mut cap);
        let mut bad = Message::GoToMeasurementAck.to_bytes();
        bad[4] ^= 0xFF;
        cap.extend(bad);
        Message::Error { code: DeviceErrorCode(41), extra: vec![] }.encode_into(&mut cap);
        crate::frame::encode_frame_into(0x36, &[0x10, 0x20, 2, 0], &mut cap); // truncated item
        cap.extend(&[0xFA, 0xFF, 0x36][..]); // truncated tail

        let (values, summary) = decode_capture(&cap);
        assert_eq!(values.len(), 4);
        assert_eq!(values[0]["msg"], "DeviceID");
        assert_eq!(values[0]["device_id"], "03701A2B");
        let d = &values[1];
        assert_eq!(d["msg"], "MTData2");
        assert_eq!(d["packet_counter"], 7);
        assert_eq!(d["sample_time_fine"], 1234);
        assert_eq!(d["quaternion"], json!([1.0, 0.0, 0.0, 0.0]));
        assert_eq!(d["acceleration"], json!([0.0, 0.5, 9.75]));
        assert_eq!(d["status_word"], 3);
        assert_eq!(d["frame"], "NED");
        assert_eq!(d["precision"], json!({"quaternion": "float32", "acceleration": "fp1220"}));
        assert_eq!(d["unknown_items"][0]["data_id"], "0x7010");
        assert_eq!(values[2]["msg"], "Error");
        assert_eq!(values[2]["code"], 41);
        assert_eq!(values[2]["name"], "DATAOVERFLOW");
        assert_eq!(values[3]["msg"], "MTData2");
        assert!(values[3]["error"].as_str().unwrap().contains("0x1020"));
        assert_eq!(
            summary,
            CaptureSummary { frames: 4, checksum_errors: 1, skipped_bytes: 3 + 5 + 3, malformed: 1, unknown_items: 1, mtdata2: 1 }
        );
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(48))]

        /// A realistic stream (full-output MTData2 in all precisions, garbage, a bad checksum)
        /// replayed in random chunks of 1..=100 bytes decodes exactly as in one piece.
        #[test]
        fn random_chunk_replay_matches_whole(
            chunks in proptest::collection::vec(1usize..=100, 1..50),
            seed in 0u32..1000,
        ) {
            let mut cap = Vec::new();
            for i in 0..60u32 {
                let p = Precision::ALL[((i + seed) % 4) as usize];
                let f = CoordinateFrame::ALL[((i + seed) % 3) as usize];
                let t = (i + seed) as f64 * 0.0025;
                let d = MtData2 { items: vec![
                    DataItem::new(DataValue::PacketCounter(i as u16), p, f),
                    DataItem::new(DataValue::SampleTimeFine(i * 25), p, f),
                    DataItem::new(DataValue::Quaternion([t.cos(), 0.0, 0.0, t.sin()]), p, f),
                    DataItem::new(DataValue::Acceleration([t, -t, 9.81]), p, f),
                    DataItem::new(DataValue::RateOfTurn([0.1, 0.2, t]), p, f),
                    DataItem::new(DataValue::MagneticField([0.4, 0.0, -0.9]), p, f),
                    DataItem::new(DataValue::Temperature(25.0 + t), p, f),
                    DataItem::new(DataValue::StatusWord(3), p, f),
                ], unknown: vec![] };
                let mut frame = Message::MtData2(d).to_bytes();
                if i % 17 == 5 { *frame.last_mut().unwrap() ^= 0x40; }
                cap.extend(frame);
                if i % 13 == 0 { cap.extend([0x00, 0xFA, 0x12, (seed % 250) as u8]); }
            }
            let (whole, whole_summary) = decode_capture(&cap);
            let mut dec = CaptureDecoder::new();
            let mut pieces = Vec::new();
            let (mut pos, mut k) = (0, 0);
            while pos < cap.len() {
                let n = chunks[k % chunks.len()].min(cap.len() - pos);
                pieces.extend(dec.push(&cap[pos..pos + n]));
                pos += n;
                k += 1;
            }
            proptest::prop_assert_eq!(dec.finish(), whole_summary);
            proptest::prop_assert_eq!(pieces, whole);
            // The four corrupted frames at least; a preamble and bus id that happen to occur
            // inside payload bytes make a false candidate that fails its checksum too.
            proptest::prop_assert!(whole_summary.checksum_errors >= 4);
            proptest::prop_assert_eq!(whole_summary.mtdata2, 56);
        }
    }
}
