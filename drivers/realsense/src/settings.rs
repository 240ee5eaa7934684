//! What to ask of a camera: streams, resolution, rate and options. Plain data, parsed from the
//! box configuration (`[device.d435]`, `[device.t265]`; unknown keys are refused).

use serde::{Deserialize, Serialize};

/// D435 streams and options. Every option left out keeps the camera's own setting.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct D435Settings {
    /// Resolution and rate of all four streams (colour RGB8, depth Z16, IR1/IR2 Y8).
    pub width: u32,
    pub height: u32,
    pub fps: u32,
    pub color: bool,
    pub depth: bool,
    /// Both infrared imagers.
    pub infrared: bool,
    /// IR projector on (`emitter_enabled`).
    pub emitter: Option<bool>,
    /// Projector power, mW (0-360 on a D435).
    pub laser_power: Option<f32>,
    /// Auto exposure of the stereo and colour sensors.
    pub auto_exposure: Option<bool>,
    /// librealsense's global time: camera clock mapped to the host clock (domain global-time).
    pub global_time: Option<bool>,
    /// `inter_cam_sync_mode`: 0 default, 1 master, 2 slave (hardware sync cable).
    pub inter_cam_sync_mode: Option<u8>,
}

impl Default for D435Settings {
    fn default() -> Self {
        D435Settings {
            width: 848,
            height: 480,
            fps: 30,
            color: true,
            depth: true,
            infrared: true,
            emitter: None,
            laser_power: None,
            auto_exposure: None,
            global_time: None,
            inter_cam_sync_mode: None,
        }
    }
}

/// Frame rates of the D400 sensors. Whether a resolution exists at a rate is left to the SDK,
/// which refuses an unsupported profile when the pipeline starts (an error naming the stream).
const D435_RATES: &[u32] = &[6, 15, 30, 60, 90];

impl D435Settings {
    /// Checks the values against what a D435 can do; the error names the key.
    pub fn check(&self) -> Result<(), String> {
        if self.width == 0 || self.height == 0 || self.width > 1920 || self.height > 1080 {
            return Err(format!("width/height {}x{}: at most 1920x1080", self.width, self.height));
        }
        if !D435_RATES.contains(&self.fps) {
            return Err(format!("fps {}: a D435 streams at {:?}", self.fps, D435_RATES));
        }
        if let Some(p) = self.laser_power {
            if !(0.0..=360.0).contains(&p) {
                return Err(format!("laser_power {p}: 0 to 360 mW"));
            }
        }
        if let Some(m) = self.inter_cam_sync_mode {
            if m > 2 {
                return Err(format!("inter_cam_sync_mode {m}: 0 (default), 1 (master) or 2 (slave)"));
            }
        }
        if !(self.color || self.depth || self.infrared) {
            return Err("color, depth and infrared are all off: nothing to record".into());
        }
        Ok(())
    }
}

/// T265 streams and options.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct T265Settings {
    /// Also record both fisheye imagers (848x800 Y8 at 30 fps).
    pub fisheye: bool,
    /// `enable_mapping`: build a map to correct drift.
    pub mapping: Option<bool>,
    /// `enable_relocalization`: jump back onto the map when a known place is seen.
    pub relocalization: Option<bool>,
    /// `enable_pose_jumping`: allow the pose to jump on relocalisation (off keeps it smooth).
    pub pose_jumping: Option<bool>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_boxs_profile_and_checks_name_the_key() {
        let d = D435Settings::default();
        assert_eq!((d.width, d.height, d.fps), (848, 480, 30));
        assert!(d.check().is_ok());
        let bad = D435Settings { fps: 25, ..D435Settings::default() };
        assert!(bad.check().unwrap_err().starts_with("fps 25"));
        let bad = D435Settings { laser_power: Some(400.0), ..D435Settings::default() };
        assert!(bad.check().unwrap_err().starts_with("laser_power"));
        let bad = D435Settings { width: 0, ..D435Settings::default() };
        assert!(bad.check().unwrap_err().starts_with("width/height"));
    }
}
