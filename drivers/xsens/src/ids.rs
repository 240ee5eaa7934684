//! Identifiers of the Xbus protocol: message ids, data identifiers with their precision and
//! coordinate-frame bits, and baud-rate codes (xspublic `xsxbusmessageid.h`,
//! `xsdataidentifier.h`, `xsbaudcode.h`).

use serde::{Deserialize, Serialize};
use std::fmt;

/// Message identifiers. A command's acknowledgement is its MID + 1.
pub mod mid {
    pub const REQ_DID: u8 = 0x00;
    pub const DEVICE_ID: u8 = 0x01;
    pub const GO_TO_MEASUREMENT: u8 = 0x10;
    pub const GO_TO_MEASUREMENT_ACK: u8 = 0x11;
    pub const REQ_FW_REV: u8 = 0x12;
    pub const FIRMWARE_REV: u8 = 0x13;
    pub const SET_BAUDRATE: u8 = 0x18;
    pub const SET_BAUDRATE_ACK: u8 = 0x19;
    pub const REQ_PRODUCT_CODE: u8 = 0x1C;
    pub const PRODUCT_CODE: u8 = 0x1D;
    pub const REQ_HARDWARE_VERSION: u8 = 0x1E;
    pub const HARDWARE_VERSION: u8 = 0x1F;
    pub const GO_TO_CONFIG: u8 = 0x30;
    pub const GO_TO_CONFIG_ACK: u8 = 0x31;
    pub const MT_DATA2: u8 = 0x36;
    pub const WAKE_UP: u8 = 0x3E;
    pub const WAKE_UP_ACK: u8 = 0x3F;
    pub const RESET: u8 = 0x40;
    pub const RESET_ACK: u8 = 0x41;
    pub const ERROR: u8 = 0x42;
    pub const WARNING: u8 = 0x43;
    pub const SET_OUTPUT_CONFIGURATION: u8 = 0xC0;
    pub const SET_OUTPUT_CONFIGURATION_ACK: u8 = 0xC1;
}

/// Numeric format of the real values of a data item (`id & 0x0003`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    Float32,
    Fp1220,
    Fp1632,
    Float64,
}

impl Precision {
    pub const ALL: [Precision; 4] = [Precision::Float32, Precision::Fp1220, Precision::Fp1632, Precision::Float64];

    pub fn from_bits(id: u16) -> Precision {
        match id & 0x0003 {
            0 => Precision::Float32,
            1 => Precision::Fp1220,
            2 => Precision::Fp1632,
            _ => Precision::Float64,
        }
    }

    pub fn bits(self) -> u16 {
        self as u16
    }

    /// Bytes per value on the wire (`XsMessage_getFPValueSize`): fp16.32 is 6 bytes.
    pub fn value_size(self) -> usize {
        match self {
            Precision::Float32 | Precision::Fp1220 => 4,
            Precision::Fp1632 => 6,
            Precision::Float64 => 8,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Precision::Float32 => "float32",
            Precision::Fp1220 => "fp1220",
            Precision::Fp1632 => "fp1632",
            Precision::Float64 => "float64",
        }
    }
}

/// Coordinate frame of orientation, acceleration, angular velocity, magnetic and velocity
/// data (`id & 0x000C`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
pub enum CoordinateFrame {
    #[default]
    #[serde(rename = "ENU", alias = "enu")]
    Enu,
    #[serde(rename = "NED", alias = "ned")]
    Ned,
    #[serde(rename = "NWU", alias = "nwu")]
    Nwu,
}

impl CoordinateFrame {
    pub const ALL: [CoordinateFrame; 3] = [CoordinateFrame::Enu, CoordinateFrame::Ned, CoordinateFrame::Nwu];

    /// `None` for the reserved value 0xC.
    pub fn from_bits(id: u16) -> Option<CoordinateFrame> {
        match id & 0x000C {
            0x0 => Some(CoordinateFrame::Enu),
            0x4 => Some(CoordinateFrame::Ned),
            0x8 => Some(CoordinateFrame::Nwu),
            _ => None,
        }
    }

    pub fn bits(self) -> u16 {
        match self {
            CoordinateFrame::Enu => 0x0,
            CoordinateFrame::Ned => 0x4,
            CoordinateFrame::Nwu => 0x8,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            CoordinateFrame::Enu => "ENU",
            CoordinateFrame::Ned => "NED",
            CoordinateFrame::Nwu => "NWU",
        }
    }
}

/// How a data item's payload is laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// `n` reals in the item's precision.
    Reals(usize),
    U8,
    U16,
    U32,
    U64,
    /// 12 bytes: u32 ns, u16 year, u8 month, day, hour, minute, second, flags.
    UtcTime,
}

macro_rules! data_kinds {
    ($( $variant:ident = $type_id:literal, $name:literal, $layout:expr, $framed:literal; )+) => {
        /// The MTData2 data types this crate decodes (type id = identifier `& 0xFFF0`).
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum DataKind { $( $variant ),+ }

        impl DataKind {
            pub const ALL: &'static [DataKind] = &[ $( DataKind::$variant ),+ ];

            /// Identifier with precision and frame bits cleared (`XDI_FullTypeMask`).
            pub fn type_id(self) -> u16 {
                match self { $( DataKind::$variant => $type_id ),+ }
            }

            /// Xsens' name in snake_case, used as the JSON key.
            pub fn name(self) -> &'static str {
                match self { $( DataKind::$variant => $name ),+ }
            }

            pub fn layout(self) -> Layout {
                match self { $( DataKind::$variant => $layout ),+ }
            }

            /// Whether the coordinate-frame bits apply to this kind.
            pub fn has_frame(self) -> bool {
                match self { $( DataKind::$variant => $framed ),+ }
            }

            pub fn from_type_id(type_id: u16) -> Option<DataKind> {
                match type_id { $( $type_id => Some(DataKind::$variant), )+ _ => None }
            }
        }
    };
}

data_kinds! {
    Temperature = 0x0810, "temperature", Layout::Reals(1), false;
    UtcTime = 0x1010, "utc_time", Layout::UtcTime, false;
    PacketCounter = 0x1020, "packet_counter", Layout::U16, false;
    Itow = 0x1030, "itow", Layout::U32, false;
    SampleTimeFine = 0x1060, "sample_time_fine", Layout::U32, false;
    SampleTimeCoarse = 0x1070, "sample_time_coarse", Layout::U32, false;
    PacketCounter8 = 0x1090, "packet_counter8", Layout::U8, false;
    SampleTime64 = 0x10A0, "sample_time64", Layout::U64, false;
    Quaternion = 0x2010, "quaternion", Layout::Reals(4), true;
    RotationMatrix = 0x2020, "rotation_matrix", Layout::Reals(9), true;
    EulerAngles = 0x2030, "euler_angles", Layout::Reals(3), true;
    BaroPressure = 0x3010, "baro_pressure", Layout::U32, false;
    DeltaV = 0x4010, "delta_v", Layout::Reals(3), true;
    Acceleration = 0x4020, "acceleration", Layout::Reals(3), true;
    FreeAcceleration = 0x4030, "free_acceleration", Layout::Reals(3), true;
    AccelerationHr = 0x4040, "acceleration_hr", Layout::Reals(3), true;
    AltitudeEllipsoid = 0x5020, "altitude_ellipsoid", Layout::Reals(1), false;
    PositionEcef = 0x5030, "position_ecef", Layout::Reals(3), false;
    LatLon = 0x5040, "lat_lon", Layout::Reals(2), false;
    RateOfTurn = 0x8020, "rate_of_turn", Layout::Reals(3), true;
    DeltaQ = 0x8030, "delta_q", Layout::Reals(4), true;
    RateOfTurnHr = 0x8040, "rate_of_turn_hr", Layout::Reals(3), true;
    MagneticField = 0xC020, "magnetic_field", Layout::Reals(3), true;
    VelocityXyz = 0xD010, "velocity_xyz", Layout::Reals(3), true;
    StatusByte = 0xE010, "status_byte", Layout::U8, false;
    StatusWord = 0xE020, "status_word", Layout::U32, false;
}

impl DataKind {
    /// Payload size of one item of this kind at `precision`.
    pub fn payload_size(self, precision: Precision) -> usize {
        match self.layout() {
            Layout::Reals(n) => n * precision.value_size(),
            Layout::U8 => 1,
            Layout::U16 => 2,
            Layout::U32 => 4,
            Layout::U64 => 8,
            Layout::UtcTime => 12,
        }
    }

    pub fn has_precision(self) -> bool {
        matches!(self.layout(), Layout::Reals(_))
    }
}

/// A 16-bit MTData2 data identifier `0xGGTF`: group and type, then frame and precision bits.
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(transparent)]
pub struct DataId(pub u16);

impl fmt::Debug for DataId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "DataId({:#06x})", self.0)
    }
}

impl fmt::Display for DataId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:#06x}", self.0)
    }
}

impl DataId {
    /// Identifier for `kind`; precision and frame bits are set only where they apply.
    pub fn new(kind: DataKind, precision: Precision, frame: CoordinateFrame) -> DataId {
        let mut id = kind.type_id();
        if kind.has_precision() {
            id |= precision.bits();
        }
        if kind.has_frame() {
            id |= frame.bits();
        }
        DataId(id)
    }

    pub fn type_id(self) -> u16 {
        self.0 & 0xFFF0
    }

    pub fn kind(self) -> Option<DataKind> {
        DataKind::from_type_id(self.type_id())
    }

    pub fn precision(self) -> Precision {
        Precision::from_bits(self.0)
    }

    pub fn frame(self) -> Option<CoordinateFrame> {
        CoordinateFrame::from_bits(self.0)
    }
}

/// Serial baud rates the MTi understands, with their one-byte codes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "u32", into = "u32")]
pub enum BaudRate {
    B4800,
    B9600,
    B14400,
    B19200,
    B28800,
    B38400,
    B57600,
    B76800,
    B115200,
    B230400,
    B460800,
    B921600,
    B2000000,
    B3500000,
    B4000000,
}

impl BaudRate {
    pub const ALL: [BaudRate; 15] = [
        BaudRate::B4800,
        BaudRate::B9600,
        BaudRate::B14400,
        BaudRate::B19200,
        BaudRate::B28800,
        BaudRate::B38400,
        BaudRate::B57600,
        BaudRate::B76800,
        BaudRate::B115200,
        BaudRate::B230400,
        BaudRate::B460800,
        BaudRate::B921600,
        BaudRate::B2000000,
        BaudRate::B3500000,
        BaudRate::B4000000,
    ];

    pub fn bps(self) -> u32 {
        match self {
            BaudRate::B4800 => 4800,
            BaudRate::B9600 => 9600,
            BaudRate::B14400 => 14400,
            BaudRate::B19200 => 19200,
            BaudRate::B28800 => 28800,
            BaudRate::B38400 => 38400,
            BaudRate::B57600 => 57600,
            BaudRate::B76800 => 76800,
            BaudRate::B115200 => 115200,
            BaudRate::B230400 => 230400,
            BaudRate::B460800 => 460800,
            BaudRate::B921600 => 921600,
            BaudRate::B2000000 => 2_000_000,
            BaudRate::B3500000 => 3_500_000,
            BaudRate::B4000000 => 4_000_000,
        }
    }

    /// Code sent in SetBaudrate. 921600 uses 0x0A (MTi firmware >= 2.4.6); the legacy 0x80 is
    /// accepted by [`BaudRate::from_code`].
    pub fn code(self) -> u8 {
        match self {
            BaudRate::B4800 => 0x0B,
            BaudRate::B9600 => 0x09,
            BaudRate::B14400 => 0x08,
            BaudRate::B19200 => 0x07,
            BaudRate::B28800 => 0x06,
            BaudRate::B38400 => 0x05,
            BaudRate::B57600 => 0x04,
            BaudRate::B76800 => 0x03,
            BaudRate::B115200 => 0x02,
            BaudRate::B230400 => 0x01,
            BaudRate::B460800 => 0x00,
            BaudRate::B921600 => 0x0A,
            BaudRate::B2000000 => 0x0C,
            BaudRate::B3500000 => 0x0E,
            BaudRate::B4000000 => 0x0D,
        }
    }

    pub fn from_code(code: u8) -> Option<BaudRate> {
        if code == 0x80 {
            return Some(BaudRate::B921600);
        }
        BaudRate::ALL.into_iter().find(|b| b.code() == code)
    }

    pub fn from_bps(bps: u32) -> Option<BaudRate> {
        BaudRate::ALL.into_iter().find(|b| b.bps() == bps)
    }
}

impl TryFrom<u32> for BaudRate {
    type Error = String;
    fn try_from(bps: u32) -> Result<Self, String> {
        BaudRate::from_bps(bps).ok_or_else(|| format!("{bps} is not a baud rate the MTi supports"))
    }
}

impl From<BaudRate> for u32 {
    fn from(b: BaudRate) -> u32 {
        b.bps()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn data_id_bits() {
        let id = DataId::new(DataKind::Acceleration, Precision::Fp1632, CoordinateFrame::Ned);
        assert_eq!(id.0, 0x4026);
        assert_eq!(id.kind(), Some(DataKind::Acceleration));
        assert_eq!(id.precision(), Precision::Fp1632);
        assert_eq!(id.frame(), Some(CoordinateFrame::Ned));
        // Frame bits do not apply to temperature, precision does not apply to counters.
        assert_eq!(DataId::new(DataKind::Temperature, Precision::Float64, CoordinateFrame::Nwu).0, 0x0813);
        assert_eq!(DataId::new(DataKind::PacketCounter, Precision::Float64, CoordinateFrame::Nwu).0, 0x1020);
        assert_eq!(DataId(0x201C).frame(), None);
    }

    #[test]
    fn type_ids_are_distinct() {
        for (i, a) in DataKind::ALL.iter().enumerate() {
            assert_eq!(a.type_id() & 0x000F, 0);
            for b in &DataKind::ALL[i + 1..] {
                assert_ne!(a.type_id(), b.type_id());
                assert_ne!(a.name(), b.name());
            }
        }
    }

    #[test]
    fn baud_codes() {
        assert_eq!(BaudRate::B115200.code(), 0x02);
        assert_eq!(BaudRate::B460800.code(), 0x00);
        assert_eq!(BaudRate::from_code(0x80), Some(BaudRate::B921600));
        assert_eq!(BaudRate::from_code(0x0A), Some(BaudRate::B921600));
        assert_eq!(BaudRate::from_code(0x0F), None);
        for b in BaudRate::ALL {
            assert_eq!(BaudRate::from_code(b.code()), Some(b));
            assert_eq!(BaudRate::from_bps(b.bps()), Some(b));
        }
    }
}
