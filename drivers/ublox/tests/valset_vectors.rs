//! CFG-VALSET/VALGET/VALDEL bytes against pyubx2 (vectors/gen_pyubx2_vectors.py -> pyubx2_vectors.json).
use sensorbox_ublox::cfg::{keys, valdel_frame, valget_request, valset_frame, CfgItem, Layers, ReadLayer};
use sensorbox_ublox::device::{BaseConfig, BaseMode, ReceiverPort, RoverConfig};

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn vectors() -> serde_json::Value {
    let p = format!("{}/tests/vectors/pyubx2_vectors.json", env!("CARGO_MANIFEST_DIR"));
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn group_items(group: &str) -> (Vec<CfgItem>, Layers) {
    match group {
        "rover" => {
            let c = RoverConfig::default();
            (c.items().unwrap().into_iter().map(|n| n.item).collect(), c.layers)
        }
        "base_svin" => {
            let c = BaseConfig {
                mode: BaseMode::SurveyIn { min_duration_s: 120, acc_limit_m: 0.025 },
                port: ReceiverPort::Uart2,
                rtcm_messages: vec![1005, 1074, 1084, 1094, 1124, 1230],
                layers: Layers::RAM,
            };
            (c.items().unwrap().into_iter().map(|n| n.item).collect(), c.layers)
        }
        "base_fixed" => {
            let c = BaseConfig {
                mode: BaseMode::FixedEcef { x_m: -2386072.7310, y_m: -3922192.5049, z_m: 4414363.4131, acc_m: 0.05 },
                port: ReceiverPort::Uart2,
                rtcm_messages: vec![],
                layers: Layers::ALL,
            };
            // The pyubx2 group holds only the position keys; drop the RTCM3 output-protocol key.
            (c.items().unwrap().into_iter().map(|n| n.item).filter(|i| i.key != keys::UART2OUTPROT_RTCM3X).collect(), c.layers)
        }
        g => panic!("{g}"),
    }
}

#[test]
fn every_single_key_valset_equals_pyubx2() {
    let v = vectors();
    let mut n = 0;
    for s in v["single"].as_array().unwrap() {
        let key = s["key"].as_u64().unwrap() as u32;
        let layers = Layers(s["layers"].as_u64().unwrap() as u8);
        let value = s["value"].as_i64().unwrap();
        let (items, _) = group_items(s["group"].as_str().unwrap());
        // Our config builders must produce this key with this value (key ids checked by name via pyubx2).
        let ours = items.iter().find(|i| i.key == key).unwrap_or_else(|| panic!("{} {key:#x} missing", s["name"]));
        assert_eq!(*ours, CfgItem::signed(key, value).unwrap(), "{}", s["name"]);
        assert_eq!(hex(&valset_frame(&[*ours], layers).unwrap()), s["hex"].as_str().unwrap(), "{}", s["name"]);
        n += 1;
    }
    assert_eq!(n, 37);
}

#[test]
fn combined_valset_equals_pyubx2() {
    let v = vectors();
    for (group, c) in v["combined"].as_object().unwrap() {
        let (items, layers) = group_items(group);
        assert_eq!(layers.0 as u64, c["layers"].as_u64().unwrap());
        assert_eq!(hex(&valset_frame(&items, layers).unwrap()), c["hex"].as_str().unwrap(), "{group}");
    }
}

#[test]
fn valget_and_valdel_equal_pyubx2() {
    let v = vectors();
    let get = valget_request(&[keys::RATE_MEAS, keys::NAV_PVT.usb, keys::NAVHPG_DGNSSMODE], ReadLayer::Ram, 0).unwrap();
    assert_eq!(hex(&get), v["valget_ram"].as_str().unwrap());
    let del = valdel_frame(&[keys::RATE_MEAS, keys::NAVHPG_DGNSSMODE], Layers::BBR.union(Layers::FLASH)).unwrap();
    assert_eq!(hex(&del), v["valdel_bbr_flash"].as_str().unwrap());
}
