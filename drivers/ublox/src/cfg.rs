//! Raw key/value configuration codec for u-blox Gen9 (CFG-VALSET / CFG-VALGET / CFG-VALDEL).
//!
//! Any 32-bit key id is accepted: the value size comes from bits 28..30 of the id (u-blox F9 interface
//! description, "Configuration data"), so keys missing from the `ublox` crate's closed table
//! (e.g. CFG-NAVHPG-DGNSSMODE) work, and VALGET responses are walked to the end.

use serde::{Deserialize, Serialize};

use crate::ubx::{id, ubx_frame};

/// At most 64 key/value pairs per VALSET/VALGET/VALDEL message.
pub const MAX_KEYS_PER_MESSAGE: usize = 64;

/// Configuration layers for VALSET (bit mask) and VALDEL (BBR/flash only).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Layers(pub u8);

impl Layers {
    pub const RAM: Layers = Layers(0x01);
    pub const BBR: Layers = Layers(0x02);
    pub const FLASH: Layers = Layers(0x04);
    pub const ALL: Layers = Layers(0x07);
    pub const fn union(self, o: Layers) -> Layers {
        Layers(self.0 | o.0)
    }
}

/// Layer to read with VALGET.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ReadLayer {
    Ram = 0,
    Bbr = 1,
    Flash = 2,
    Default = 7,
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CfgError {
    #[error("configuration key {key:#010x} has reserved size code {code} in bits 28..30")]
    BadKeySize { key: u32, code: u8 },
    #[error("value {value:#x} does not fit the {size}-byte key {key:#010x}")]
    ValueTooLarge { key: u32, value: u64, size: usize },
    #[error("CFG-VALGET response truncated at byte {at} (key {key:#010x} needs {need} bytes, {have} left)")]
    Truncated { at: usize, key: u32, need: usize, have: usize },
    #[error("CFG-VALGET response too short ({0} bytes) or wrong version")]
    BadHeader(usize),
    #[error("{what}: {n} keys given, at most {max} allowed per message", max = MAX_KEYS_PER_MESSAGE)]
    TooManyKeys { what: &'static str, n: usize },
    #[error("RTCM3 message type {0} has no CFG-MSGOUT key in this driver (1005, 1074/1077, 1084/1087, 1094/1097, 1124/1127, 1230, 4072)")]
    UnsupportedRtcmMessage(u16),
    #[error("VALDEL acts on BBR and flash only, got layer mask {0:#04x}")]
    BadDeleteLayers(u8),
}

/// Value size in bytes of a key id (a 1-bit value takes one byte on the wire).
pub fn key_value_size(key: u32) -> Result<usize, CfgError> {
    match ((key >> 28) & 0x7) as u8 {
        1 | 2 => Ok(1),
        3 => Ok(2),
        4 => Ok(4),
        5 => Ok(8),
        code => Err(CfgError::BadKeySize { key, code }),
    }
}

/// One key with its value (little-endian on the wire, width from the key id).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct CfgItem {
    pub key: u32,
    pub value: u64,
}

impl CfgItem {
    pub const fn new(key: u32, value: u64) -> Self {
        Self { key, value }
    }
    /// Signed value (I1..I8 keys) stored as its two's complement.
    pub fn signed(key: u32, value: i64) -> Result<Self, CfgError> {
        let size = key_value_size(key)?;
        let mask = if size == 8 { u64::MAX } else { (1u64 << (size * 8)) - 1 };
        Ok(Self { key, value: value as u64 & mask })
    }
    fn encode_into(&self, out: &mut Vec<u8>) -> Result<(), CfgError> {
        let size = key_value_size(self.key)?;
        let bits_ok = if (self.key >> 28) & 0x7 == 1 { self.value <= 1 } else { size == 8 || self.value >> (size * 8) == 0 };
        if !bits_ok {
            return Err(CfgError::ValueTooLarge { key: self.key, value: self.value, size });
        }
        out.extend_from_slice(&self.key.to_le_bytes());
        out.extend_from_slice(&self.value.to_le_bytes()[..size]);
        Ok(())
    }
}

/// CFG-VALSET frames (version 0) for `items`, split into messages of at most 64 keys.
pub fn valset_frames(items: &[CfgItem], layers: Layers) -> Result<Vec<Vec<u8>>, CfgError> {
    items.chunks(MAX_KEYS_PER_MESSAGE).map(|chunk| valset_frame(chunk, layers)).collect()
}

/// One CFG-VALSET frame (version 0, no transaction).
pub fn valset_frame(items: &[CfgItem], layers: Layers) -> Result<Vec<u8>, CfgError> {
    if items.len() > MAX_KEYS_PER_MESSAGE {
        return Err(CfgError::TooManyKeys { what: "CFG-VALSET", n: items.len() });
    }
    let mut p = vec![0x00, layers.0, 0x00, 0x00];
    for item in items {
        item.encode_into(&mut p)?;
    }
    Ok(ubx_frame(id::CFG_VALSET.0, id::CFG_VALSET.1, &p))
}

/// CFG-VALGET poll (version 0) for `keys` (wildcard group ids allowed) from `layer`, skipping `position` results.
pub fn valget_request(keys: &[u32], layer: ReadLayer, position: u16) -> Result<Vec<u8>, CfgError> {
    if keys.len() > MAX_KEYS_PER_MESSAGE {
        return Err(CfgError::TooManyKeys { what: "CFG-VALGET", n: keys.len() });
    }
    let mut p = vec![0x00, layer as u8];
    p.extend_from_slice(&position.to_le_bytes());
    for k in keys {
        p.extend_from_slice(&k.to_le_bytes());
    }
    Ok(ubx_frame(id::CFG_VALGET.0, id::CFG_VALGET.1, &p))
}

/// CFG-VALDEL (version 0) of `keys` from BBR and/or flash.
pub fn valdel_frame(keys: &[u32], layers: Layers) -> Result<Vec<u8>, CfgError> {
    if keys.len() > MAX_KEYS_PER_MESSAGE {
        return Err(CfgError::TooManyKeys { what: "CFG-VALDEL", n: keys.len() });
    }
    if layers.0 & !0x06 != 0 || layers.0 == 0 {
        return Err(CfgError::BadDeleteLayers(layers.0));
    }
    let mut p = vec![0x00, layers.0, 0x00, 0x00];
    for k in keys {
        p.extend_from_slice(&k.to_le_bytes());
    }
    Ok(ubx_frame(id::CFG_VALDEL.0, id::CFG_VALDEL.1, &p))
}

/// Walk key/value pairs (after a header of `skip` bytes).
pub fn parse_items(p: &[u8], skip: usize) -> Result<Vec<CfgItem>, CfgError> {
    let mut items = Vec::new();
    let mut at = skip;
    while at < p.len() {
        if p.len() - at < 4 {
            return Err(CfgError::Truncated { at, key: 0, need: 4, have: p.len() - at });
        }
        let key = u32::from_le_bytes([p[at], p[at + 1], p[at + 2], p[at + 3]]);
        let size = key_value_size(key)?;
        let have = p.len() - at - 4;
        if have < size {
            return Err(CfgError::Truncated { at, key, need: size, have });
        }
        let mut v = [0u8; 8];
        v[..size].copy_from_slice(&p[at + 4..at + 4 + size]);
        items.push(CfgItem { key, value: u64::from_le_bytes(v) });
        at += 4 + size;
    }
    Ok(items)
}

/// Parse a CFG-VALGET response payload (version 1): (layer, position, items).
pub fn parse_valget_response(p: &[u8]) -> Result<(u8, u16, Vec<CfgItem>), CfgError> {
    if p.len() < 4 || p[0] != 1 {
        return Err(CfgError::BadHeader(p.len()));
    }
    Ok((p[1], u16::from_le_bytes([p[2], p[3]]), parse_items(p, 4)?))
}

/// Key ids used by the driver. Source: reference notes `ublox-zed-f9p.md` section 6 (checked against the
/// `ublox` 0.10 table and pyubx2's configdb); DGNSSMODE is not in `ublox` 0.10.
pub mod keys {
    pub const RATE_MEAS: u32 = 0x3021_0001;
    pub const RATE_NAV: u32 = 0x3021_0002;
    pub const RATE_TIMEREF: u32 = 0x2021_0003;
    pub const NAVSPG_DYNMODEL: u32 = 0x2011_0021;
    pub const NAVHPG_DGNSSMODE: u32 = 0x2014_0011;
    pub const USBINPROT_UBX: u32 = 0x1077_0001;
    pub const USBINPROT_NMEA: u32 = 0x1077_0002;
    pub const USBINPROT_RTCM3X: u32 = 0x1077_0004;
    pub const USBOUTPROT_UBX: u32 = 0x1078_0001;
    pub const USBOUTPROT_NMEA: u32 = 0x1078_0002;
    pub const USBOUTPROT_RTCM3X: u32 = 0x1078_0004;
    pub const UART1_BAUDRATE: u32 = 0x4052_0001;
    pub const UART2_BAUDRATE: u32 = 0x4053_0001;
    pub const UART2INPROT_RTCM3X: u32 = 0x1075_0004;
    pub const UART2OUTPROT_RTCM3X: u32 = 0x1076_0004;
    pub const TMODE_MODE: u32 = 0x2003_0001;
    pub const TMODE_POS_TYPE: u32 = 0x2003_0002;
    pub const TMODE_ECEF_X: u32 = 0x4003_0003;
    pub const TMODE_ECEF_Y: u32 = 0x4003_0004;
    pub const TMODE_ECEF_Z: u32 = 0x4003_0005;
    pub const TMODE_ECEF_X_HP: u32 = 0x2003_0006;
    pub const TMODE_ECEF_Y_HP: u32 = 0x2003_0007;
    pub const TMODE_ECEF_Z_HP: u32 = 0x2003_0008;
    pub const TMODE_FIXED_POS_ACC: u32 = 0x4003_000F;
    pub const TMODE_SVIN_MIN_DUR: u32 = 0x4003_0010;
    pub const TMODE_SVIN_ACC_LIMIT: u32 = 0x4003_0011;

    /// CFG-MSGOUT keys for one message, per output port.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub struct MsgOut {
        pub name: &'static str,
        pub uart1: u32,
        pub uart2: u32,
        pub usb: u32,
    }

    // The F9 key layout puts I2C, UART1, UART2, USB, SPI at base+0..4 for each message.
    const fn msgout(name: &'static str, i2c: u32) -> MsgOut {
        MsgOut { name, uart1: i2c + 1, uart2: i2c + 2, usb: i2c + 3 }
    }
    pub const NAV_PVT: MsgOut = msgout("NAV-PVT", 0x2091_0006);
    pub const NAV_HPPOSLLH: MsgOut = msgout("NAV-HPPOSLLH", 0x2091_0033);
    pub const NAV_COV: MsgOut = msgout("NAV-COV", 0x2091_0083);
    pub const NAV_STATUS: MsgOut = msgout("NAV-STATUS", 0x2091_001A);
    pub const NAV_RELPOSNED: MsgOut = msgout("NAV-RELPOSNED", 0x2091_008D);
    pub const NAV_SAT: MsgOut = msgout("NAV-SAT", 0x2091_0015);
    pub const NAV_EOE: MsgOut = msgout("NAV-EOE", 0x2091_015F);
    pub const NAV_SVIN: MsgOut = msgout("NAV-SVIN", 0x2091_0088);
    pub const RXM_RTCM: MsgOut = msgout("RXM-RTCM", 0x2091_0268);
    pub const RXM_RAWX: MsgOut = msgout("RXM-RAWX", 0x2091_02A4);
    pub const RXM_SFRBX: MsgOut = msgout("RXM-SFRBX", 0x2091_0231);
    pub const MON_HW: MsgOut = msgout("MON-HW", 0x2091_01B4);
    pub const TIM_TP: MsgOut = msgout("TIM-TP", 0x2091_017D);
    pub const NMEA_GGA: MsgOut = msgout("NMEA-GGA", 0x2091_00BA);
    pub const NMEA_RMC: MsgOut = msgout("NMEA-RMC", 0x2091_00AB);
    pub const NMEA_GST: MsgOut = msgout("NMEA-GST", 0x2091_00D3);
    pub const RTCM_1005: MsgOut = msgout("RTCM3-1005", 0x2091_02BD);
    pub const RTCM_1074: MsgOut = msgout("RTCM3-1074", 0x2091_035E);
    pub const RTCM_1077: MsgOut = msgout("RTCM3-1077", 0x2091_02CC);
    pub const RTCM_1084: MsgOut = msgout("RTCM3-1084", 0x2091_0363);
    pub const RTCM_1087: MsgOut = msgout("RTCM3-1087", 0x2091_02D1);
    pub const RTCM_1094: MsgOut = msgout("RTCM3-1094", 0x2091_0368);
    pub const RTCM_1097: MsgOut = msgout("RTCM3-1097", 0x2091_0318);
    pub const RTCM_1124: MsgOut = msgout("RTCM3-1124", 0x2091_036D);
    pub const RTCM_1127: MsgOut = msgout("RTCM3-1127", 0x2091_02D6);
    pub const RTCM_1230: MsgOut = msgout("RTCM3-1230", 0x2091_0303);
    pub const RTCM_4072_0: MsgOut = msgout("RTCM3-4072.0", 0x2091_02FE);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_sizes_from_id() {
        assert_eq!(key_value_size(keys::USBINPROT_UBX).unwrap(), 1); // L
        assert_eq!(key_value_size(keys::NAV_PVT.usb).unwrap(), 1); // U1
        assert_eq!(key_value_size(keys::RATE_MEAS).unwrap(), 2); // U2
        assert_eq!(key_value_size(keys::UART1_BAUDRATE).unwrap(), 4); // U4
        assert_eq!(key_value_size(0x5000_0001).unwrap(), 8);
        assert!(matches!(key_value_size(0x0000_0001), Err(CfgError::BadKeySize { code: 0, .. })));
        assert!(matches!(key_value_size(0x7000_0001), Err(CfgError::BadKeySize { code: 7, .. })));
    }

    #[test]
    fn msgout_keys_match_reference_table() {
        // Reference notes section 6 lists these USB/UART ids explicitly.
        assert_eq!(keys::NAV_PVT.usb, 0x2091_0009);
        assert_eq!(keys::NAV_PVT.uart1, 0x2091_0007);
        assert_eq!(keys::NAV_HPPOSLLH.usb, 0x2091_0036);
        assert_eq!(keys::NAV_COV.usb, 0x2091_0086);
        assert_eq!(keys::NAV_RELPOSNED.usb, 0x2091_0090);
        assert_eq!(keys::NAV_STATUS.usb, 0x2091_001D);
        assert_eq!(keys::NAV_SAT.usb, 0x2091_0018);
        assert_eq!(keys::NAV_EOE.usb, 0x2091_0162);
        assert_eq!(keys::RXM_RTCM.usb, 0x2091_026B);
        assert_eq!(keys::RXM_RAWX.usb, 0x2091_02A7);
        assert_eq!(keys::RXM_SFRBX.usb, 0x2091_0234);
        assert_eq!(keys::MON_HW.usb, 0x2091_01B7);
        assert_eq!(keys::TIM_TP.usb, 0x2091_0180);
        assert_eq!(keys::NAV_SVIN.usb, 0x2091_008B);
        assert_eq!(keys::NMEA_GGA.usb, 0x2091_00BD);
        assert_eq!(keys::NMEA_GST.usb, 0x2091_00D6);
        assert_eq!(keys::RTCM_1005.uart2, 0x2091_02BF);
        assert_eq!(keys::RTCM_1077.uart2, 0x2091_02CE);
        assert_eq!(keys::RTCM_1087.uart2, 0x2091_02D3);
        assert_eq!(keys::RTCM_1097.uart2, 0x2091_031A);
        assert_eq!(keys::RTCM_1127.uart2, 0x2091_02D8);
        assert_eq!(keys::RTCM_1230.uart2, 0x2091_0305);
        assert_eq!(keys::RTCM_4072_0.uart2, 0x2091_0300);
    }

    #[test]
    fn valset_splits_at_64_and_checks_values() {
        let items: Vec<CfgItem> = (0..130).map(|i| CfgItem::new(0x2091_0000 + i, 1)).collect();
        let frames = valset_frames(&items, Layers::RAM).unwrap();
        assert_eq!(frames.len(), 3);
        assert_eq!(frames[0].len(), 8 + 4 + 64 * 5);
        assert!(valset_frame(&items[..65], Layers::RAM).is_err());
        assert!(matches!(
            valset_frame(&[CfgItem::new(keys::RATE_MEAS, 70_000)], Layers::RAM),
            Err(CfgError::ValueTooLarge { .. })
        ));
        assert!(valset_frame(&[CfgItem::new(keys::USBINPROT_UBX, 2)], Layers::RAM).is_err());
    }

    #[test]
    fn valget_walk_and_truncation() {
        let mut p = vec![1, 0, 0, 0];
        p.extend_from_slice(&keys::RATE_MEAS.to_le_bytes());
        p.extend_from_slice(&100u16.to_le_bytes());
        p.extend_from_slice(&0x1001_0001u32.to_le_bytes()); // not in ublox 0.10's table
        p.push(1);
        let (layer, pos, items) = parse_valget_response(&p).unwrap();
        assert_eq!((layer, pos), (0, 0));
        assert_eq!(items, vec![CfgItem::new(keys::RATE_MEAS, 100), CfgItem::new(0x1001_0001, 1)]);
        assert!(matches!(parse_valget_response(&p[..p.len() - 1]), Err(CfgError::Truncated { .. })));
    }

    #[test]
    fn signed_values_masked() {
        assert_eq!(CfgItem::signed(keys::TMODE_ECEF_X_HP, -5).unwrap().value, 0xFB);
        assert_eq!(CfgItem::signed(keys::TMODE_ECEF_X, -1).unwrap().value, 0xFFFF_FFFF);
    }
}
