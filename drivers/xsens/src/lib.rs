//! Xsens MTi-300 driver: a sans-io Xbus codec, a device driver over any byte port, and a
//! byte-level emulator of the device for tests and simulation.
//!
//! This crate knows nothing of the `sensorbox` application; the application depends on it.

pub mod frame;
pub mod ids;
pub mod message;
pub mod mtdata2;

pub use frame::{encode_frame, Framer, FramerEvent, FramerStats, RawFrame};
pub use ids::{mid, BaudRate, CoordinateFrame, DataId, DataKind, Precision};
pub use message::{DeviceErrorCode, FirmwareRevision, Message, MessageError, OutputSetting};
pub use mtdata2::{DataItem, DataValue, ImuReading, MtData2, MtData2Error, UtcTime};

pub mod config;
pub mod driver;
pub mod emulator;
pub mod json;

pub use config::{DeviceSetup, OutputConfig};
pub use driver::{BytePort, DeviceInfo, DriverError, DriverOptions, Sample, XsensDriver};
