//! Cross-check against the `xsens-mti` crate (0.7), an independent Rust implementation.
//! It agrees with us on framing, data identifiers, float32 / float64 / fp12.20 values and the
//! integer items; it sizes fp16.32 as 8 bytes per value where Xsens' `XsMessage_getFPValueSize`
//! says 6, so it cannot read fp16.32 items at all, and its `Frame::payload()` includes the two
//! extended-length bytes for frames with payloads of 255 bytes or more (both asserted below).

use proptest::prelude::*;
use sensorbox_xsens::ids::{CoordinateFrame, DataKind, Precision};
use sensorbox_xsens::message::{Message, OutputSetting};
use sensorbox_xsens::mtdata2::{DataItem, DataValue, MtData2};
use sensorbox_xsens::DataId;
use xsens_mti::prelude as xs;
use xsens_mti::prelude::MessageDecode;

/// Frames found by xsens-mti's streaming decoder in `bytes`: (mid, payload).
fn xs_frames(bytes: &[u8]) -> Vec<(u8, Vec<u8>)> {
    let mut buf = [0u8; 2048];
    let mut dec = xs::Decoder::new(&mut buf[..]).unwrap();
    let mut out = Vec::new();
    for &b in bytes {
        if let Ok(Some(frame)) = dec.decode(b) {
            out.push((u8::from(frame.message_id()), frame.payload().unwrap().to_vec()));
        }
    }
    out
}

/// Payloads of the MTData2 items as xsens-mti splits them: (raw id, item bytes).
fn xs_items(payload: &[u8]) -> Vec<(u16, Vec<u8>)> {
    let frame_bytes = Message::Other { mid: 0x36, payload: payload.to_vec() }.to_bytes();
    let frame = xs::Frame::new(&frame_bytes[..]).unwrap();
    let data = xs::MTData2::decode(&frame).unwrap();
    data.into_iter().map(|p| {
        let p = p.unwrap();
        (p.data_id().to_wire(), p.payload().to_vec())
    }).collect()
}

#[test]
fn frames_agree_including_extended_length() {
    let mut stream = Message::GoToConfig.to_bytes();
    stream.extend(Message::SetOutputConfiguration(vec![OutputSetting { id: DataId(0x2010), frequency: 400 }]).to_bytes());
    let big = Message::Other { mid: 0x36, payload: (0..360u32).map(|i| i as u8).collect() };
    stream.extend(big.to_bytes());
    let got = xs_frames(&stream);
    assert_eq!(got.len(), 3, "{:?}", got.iter().map(|g| (g.0, g.1.len())).collect::<Vec<_>>());
    assert_eq!(got[0], (0x30, vec![]));
    assert_eq!(got[1], (0xC0, vec![0x20, 0x10, 0x01, 0x90]));
    // xsens-mti finds the extended frame and accepts its checksum, but its `Frame::payload()`
    // starts at byte 4 for extended frames too, so it hands out LENH LENL in front of the
    // payload: a second difference, asserted here so a fixed release shows up.
    assert_eq!(got[2].0, 0x36);
    assert_eq!(got[2].1.len(), 362);
    assert_eq!(&got[2].1[..2], &[0x01, 0x68]);
    let Message::Other { payload, .. } = &big else { unreachable!() };
    assert_eq!(&got[2].1[2..], &payload[..]);
}

#[test]
fn data_identifiers_agree() {
    for &kind in DataKind::ALL {
        for p in Precision::ALL {
            for f in CoordinateFrame::ALL {
                let ours = DataId::new(kind, p, f);
                let theirs = xs::DataId::from_wire(ours.0);
                if let xs::DataType::Unknown(_) = theirs.data_type() {
                    continue; // a type xsens-mti does not list
                }
                assert_eq!(u16::from(theirs.data_type()), kind.type_id(), "{kind:?}");
                if kind.has_precision() {
                    assert_eq!(u8::from(theirs.precision()), p as u8);
                }
                if kind.has_frame() {
                    assert_eq!(u8::from(theirs.coordinate_system()) as u16, f.bits());
                }
            }
        }
    }
}

fn encode(value: DataValue, p: Precision) -> Vec<u8> {
    MtData2 { items: vec![DataItem::new(value, p, CoordinateFrame::Ned)], unknown: vec![] }.encode()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    /// Our bytes, their decoder: float32 and float64 values are identical.
    #[test]
    fn float_formats_agree(v in prop::array::uniform3(-1000.0f64..1000.0)) {
        let payload = encode(DataValue::Acceleration(v), Precision::Float32);
        let (id, data) = &xs_items(&payload)[0];
        prop_assert_eq!(*id, 0x4024);
        let a = xs::Acceleration::<f32>::from_be_slice(data).unwrap();
        prop_assert_eq!([a.x, a.y, a.z], [v[0] as f32, v[1] as f32, v[2] as f32]);

        let payload = encode(DataValue::RateOfTurn(v), Precision::Float64);
        let r = xs::RateOfTurn::<f64>::from_be_slice(&xs_items(&payload)[0].1).unwrap();
        prop_assert_eq!([r.x, r.y, r.z], v);

        let payload = encode(DataValue::EulerAngles(v), Precision::Float32);
        let e = xs::EulerAngles::<f32>::from_be_slice(&xs_items(&payload)[0].1).unwrap();
        let ours = MtData2::decode(&payload).unwrap();
        let DataValue::EulerAngles(back) = ours.items[0].value else { unreachable!() };
        prop_assert_eq!([e.roll as f64, e.pitch as f64, e.yaw as f64], back);
    }

    /// fp12.20: xsens-mti hands out the raw u32; scaled as i32 / 2^20 it equals our value.
    #[test]
    fn fp1220_agrees(v in prop::array::uniform3(-2000.0f64..2000.0)) {
        let payload = encode(DataValue::MagneticField(v), Precision::Fp1220);
        let m = xs::MagneticField::<u32>::from_be_slice(&xs_items(&payload)[0].1).unwrap();
        let theirs = [m.x, m.y, m.z].map(|raw| raw as i32 as f64 / 1048576.0);
        let DataValue::MagneticField(ours) = MtData2::decode(&payload).unwrap().items[0].value else { unreachable!() };
        prop_assert_eq!(theirs, ours);
    }

    #[test]
    fn integer_items_agree(pc in any::<u16>(), stf in any::<u32>()) {
        let payload = MtData2 { items: vec![
            DataItem::new(DataValue::PacketCounter(pc), Precision::Float32, CoordinateFrame::Enu),
            DataItem::new(DataValue::SampleTimeFine(stf), Precision::Float32, CoordinateFrame::Enu),
        ], unknown: vec![] }.encode();
        let items = xs_items(&payload);
        prop_assert_eq!(xs::PacketCounter::from_be_slice(&items[0].1).unwrap().0, pc);
        prop_assert_eq!(xs::SampleTimeFine::from_be_slice(&items[1].1).unwrap().0, stf);
    }
}

/// Where we differ: fp16.32 is 6 bytes per value on the wire (XsMessage_getFPValueSize), so a
/// 3-vector item is 18 bytes. xsens-mti expects 24 and refuses the item.
#[test]
fn fp1632_is_where_xsens_mti_differs() {
    let payload = encode(DataValue::Acceleration([-0.076, 0.141, 9.832]), Precision::Fp1632);
    let (id, data) = &xs_items(&payload)[0];
    assert_eq!(*id, 0x4026);
    assert_eq!(data.len(), 18);
    assert_eq!(xs::Acceleration::<u64>::WIRE_SIZE, 24, "xsens-mti's fp16.32 size");
    assert!(xs::Acceleration::<u64>::from_be_slice(data).is_err());
    // We read it back within one fp16.32 step.
    let DataValue::Acceleration(a) = MtData2::decode(&payload).unwrap().items[0].value else { unreachable!() };
    for (got, want) in a.iter().zip([-0.076, 0.141, 9.832]) {
        assert!((got - want).abs() <= 0.5 / 4294967296.0);
    }
}
