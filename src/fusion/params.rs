//! The filter's own parameters: noise and correlation of each sensor, the `[fusion]` section of
//! a configuration file (`sensorbox fuse --config FILE`), else the built-in defaults. Every
//! default is a datasheet or driver figure, or a stated modelling assumption; none is read from
//! the simulator or fitted to its results (docs/fusion.md, "Filter parameters", gives the source
//! of each). The values used are written into `report.json` (`params`, `params_source`).

use std::path::Path;

use serde::{Deserialize, Deserializer, Serialize};

use crate::config::ConfigError;

/// Standard gravity, for datasheet figures in g.
const G0: f64 = 9.80665;

/// Noise model of the EIF. Field names are the `[fusion]` keys and the report's `params` keys.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EifParams {
    /// Gyro white noise, rad/s/√Hz (MTi-300 datasheet: 0.01 deg/s/√Hz).
    #[serde(deserialize_with = "positive")]
    pub gyro_noise: f64,
    /// Accelerometer white noise, m/s²/√Hz (MTi-300 datasheet: 60 µg/√Hz).
    #[serde(deserialize_with = "positive")]
    pub accel_noise: f64,
    /// In-run bias stabilities (MTi-300 datasheet: 10 deg/h, 15 µg), rad/s and m/s², as
    /// first-order Gauss-Markov processes with `bias_tau_s`; the prior is twice that (turn-on
    /// bias is larger).
    #[serde(deserialize_with = "positive")]
    pub gyro_bias: f64,
    #[serde(deserialize_with = "positive")]
    pub accel_bias: f64,
    /// Correlation time of the biases, s (an assumption: the datasheet gives none).
    #[serde(deserialize_with = "positive")]
    pub bias_tau_s: f64,
    /// Unmodelled motion of the box between IMU and antenna/T265 (vibration), m/√s.
    #[serde(deserialize_with = "non_negative")]
    pub position_noise: f64,
    /// T265 scale and vertical-drift priors (1-sigma) and random walks (per √s).
    #[serde(deserialize_with = "positive")]
    pub t265_scale_prior: f64,
    #[serde(deserialize_with = "non_negative")]
    pub t265_scale_walk: f64,
    #[serde(deserialize_with = "positive")]
    pub t265_vertical_prior: f64,
    #[serde(deserialize_with = "non_negative")]
    pub t265_vertical_walk: f64,
    /// T265 displacement noise at high tracker confidence: floor (m) and share of the
    /// keyframe's displacement (m/m).
    #[serde(deserialize_with = "positive")]
    pub t265_noise_floor: f64,
    #[serde(deserialize_with = "non_negative")]
    pub t265_noise_per_m: f64,
    /// The position variance the T265's driver writes at high tracker confidence, m²
    /// (realsense-ros: `linear_accel_cov` = 0.01 times `10^(3 - confidence)`, so 0.01 at
    /// confidence 3). A sample reporting more is taken as lower confidence: its displacement
    /// noise is inflated by the square root of the ratio. The level is a confidence code, not a
    /// metric variance, so it only scales the nominal noise above.
    #[serde(deserialize_with = "positive")]
    pub t265_pose_var_high: f64,
    /// T265 displacements are fused between keyframes this far apart (s).
    #[serde(deserialize_with = "positive")]
    pub t265_keyframe_s: f64,
    /// AHRS orientation: fused once per `ahrs_interval_s`; its error is correlated over
    /// `ahrs_correlation_s` (magnetic disturbances, the AHRS's own filter), so each fused
    /// sample counts as `interval / correlation` of an independent one (variance inflated).
    #[serde(deserialize_with = "positive")]
    pub ahrs_interval_s: f64,
    #[serde(deserialize_with = "positive")]
    pub ahrs_correlation_s: f64,
    /// Least 1-sigma heading error of the AHRS orientation, rad: the reported heading
    /// variance is raised to this when below. 0 for the MTi-300 (its covariance is used as
    /// reported); an unknown IMU's heading is magnetic, and a vehicle's motors and steel bend
    /// the field it reads.
    #[serde(deserialize_with = "non_negative")]
    pub ahrs_heading_sigma_min: f64,
    /// Share of the receiver's variance that is white; the rest is the correlated error.
    #[serde(deserialize_with = "fraction")]
    pub gnss_white_fraction: f64,
    /// Correlation time of the GNSS error per regime, s.
    #[serde(deserialize_with = "positive")]
    pub gnss_tau_fixed_s: f64,
    #[serde(deserialize_with = "positive")]
    pub gnss_tau_float_s: f64,
    #[serde(deserialize_with = "positive")]
    pub gnss_tau_standalone_s: f64,
    /// 1-sigma horizontal (per axis) and vertical error, m, of a fix recorded without a
    /// covariance (`sensor_msgs/NavSatFix` covariance type UNKNOWN): GPS SPS Performance
    /// Standard, 4th ed. (2008): well-designed receivers achieve 3 m horizontal and 5 m
    /// vertical 95 % of the time; taken as 1-sigma (a margin of about two for an unknown
    /// receiver, multipath and a recording's antenna).
    #[serde(deserialize_with = "positive")]
    pub fix_sigma_unknown_h: f64,
    #[serde(deserialize_with = "positive")]
    pub fix_sigma_unknown_v: f64,
    /// Mahalanobis gate for a 3-D measurement (chi-square, 3 dof, p = 0.9999).
    #[serde(deserialize_with = "positive")]
    pub gate_chi2_3: f64,
    /// Longest covariance-propagation block, s.
    #[serde(deserialize_with = "positive")]
    pub max_block_s: f64,
}

impl Default for EifParams {
    fn default() -> Self {
        EifParams {
            // MTi-300 datasheet (Movella, May 2023): gyro noise density 0.01 deg/s/√Hz, in-run
            // bias stability 10 deg/h; accelerometer 60 µg/√Hz, 15 µg.
            gyro_noise: 0.01f64.to_radians(),
            accel_noise: 60e-6 * G0,
            gyro_bias: (10.0f64 / 3600.0).to_radians(),
            accel_bias: 15e-6 * G0,
            bias_tau_s: 300.0,
            position_noise: 0.002,
            t265_scale_prior: 0.03,
            t265_scale_walk: 1e-4,
            t265_vertical_prior: 0.03,
            t265_vertical_walk: 1e-4,
            t265_noise_floor: 0.005,
            // 1 % of the distance: the low end of the 1-2 % VIO drift in
            // shared/reference/fusion-mapping.md (section 1.3).
            t265_noise_per_m: 0.01,
            t265_pose_var_high: 0.01,
            t265_keyframe_s: 0.2,
            ahrs_interval_s: 1.0,
            ahrs_correlation_s: 30.0,
            ahrs_heading_sigma_min: 0.0,
            gnss_white_fraction: 0.25,
            gnss_tau_fixed_s: 5.0,
            gnss_tau_float_s: 30.0,
            gnss_tau_standalone_s: 120.0,
            fix_sigma_unknown_h: 3.0,
            fix_sigma_unknown_v: 5.0,
            gate_chi2_3: 21.11,
            max_block_s: 0.02,
        }
    }
}

/// Which built-in defaults a session gets: the box's MTi-300 and T265, or, for a session
/// whose IMU is not an MTi-300 (an imported ROS recording), an unknown IMU and odometry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SensorClass {
    /// The box: MTi-300, ZED-F9P, T265 (the datasheet figures above).
    Box,
    /// An IMU and relative odometry of unknown make.
    Unknown,
}

impl SensorClass {
    /// The class of a session's IMU by its device kind (`mti300`, `sim-mti300`: the box).
    pub fn of_imu_kind(kind: &str) -> SensorClass {
        if kind.ends_with("mti300") {
            SensorClass::Box
        } else {
            SensorClass::Unknown
        }
    }

    pub fn describe(self) -> &'static str {
        match self {
            SensorClass::Box => "built-in defaults (MTi-300, ZED-F9P, T265)",
            SensorClass::Unknown => "built-in defaults for an unknown IMU and odometry (the session's IMU is not an MTi-300)",
        }
    }

    pub fn defaults(self) -> EifParams {
        match self {
            SensorClass::Box => EifParams::default(),
            SensorClass::Unknown => EifParams::unknown_sensors(),
        }
    }
}

impl EifParams {
    /// Defaults for an IMU and odometry of unknown make: no datasheet, so these are stated
    /// assumptions of the consumer/automotive MEMS class (docs/fusion.md, "Unknown sensors"),
    /// not fitted to any recording. The GNSS keys stay: they are receiver-independent or
    /// come with each fix.
    pub fn unknown_sensors() -> EifParams {
        EifParams {
            // Noise densities 5x the MTi-300's; bias stabilities 20x (turn-on bias larger).
            gyro_noise: 0.05f64.to_radians(),
            accel_noise: 300e-6 * G0,
            gyro_bias: (200.0f64 / 3600.0).to_radians(),
            accel_bias: 300e-6 * G0,
            // A magnetic heading on a vehicle: tens of degrees off near motors and steel.
            ahrs_heading_sigma_min: 30f64.to_radians(),
            // Wheel odometry: scale from tyre radius (5 %), 5 % of the distance as noise
            // (skid-steer slip), same keyframes.
            t265_scale_prior: 0.05,
            t265_noise_per_m: 0.05,
            ..EifParams::default()
        }
    }

    /// `[fusion]` of `text` laid over `base`: keys the file gives replace base's, the rest
    /// keep base's (the file checked as [`EifParams::parse`] checks it).
    pub fn parse_over(text: &str, path: &Path, base: &EifParams) -> Result<EifParams, ConfigError> {
        let full = EifParams::parse(text, path)?;
        let keys = fusion_keys(text);
        let mut out = serde_json::to_value(base).expect("params serialise");
        let full = serde_json::to_value(&full).expect("params serialise");
        for k in keys {
            out[&k] = full[&k].clone();
        }
        Ok(serde_json::from_value(out).expect("params from valid params"))
    }
}

/// The keys a file's `[fusion]` table gives (none when it does not parse: the file was
/// checked when it was read).
pub fn fusion_keys(text: &str) -> Vec<String> {
    let given: Option<toml::Table> = toml::from_str(text).ok();
    given.and_then(|t| t.get("fusion").and_then(|f| f.as_table()).map(|t| t.keys().cloned().collect())).unwrap_or_default()
}

fn number<'de, D: Deserializer<'de>>(d: D, ok: fn(f64) -> bool, what: &str) -> Result<f64, D::Error> {
    let v = f64::deserialize(d)?;
    if v.is_finite() && ok(v) {
        Ok(v)
    } else {
        Err(serde::de::Error::custom(format!("{v}: must be {what}")))
    }
}

fn positive<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    number(d, |v| v > 0.0, "a finite number above zero")
}

fn non_negative<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    number(d, |v| v >= 0.0, "a finite number, zero or above")
}

fn fraction<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    number(d, |v| v > 0.0 && v <= 1.0, "above 0 and at most 1")
}

/// The whole file: only `[fusion]` is read, so it may sit in a file with other sections (as
/// `[batch]` does); a wrong key or value inside it is an error naming the file, line and key.
#[derive(Deserialize)]
struct File {
    fusion: Option<EifParams>,
}

impl EifParams {
    /// `[fusion]` of the TOML text `text` (read from `path`); keys it does not give keep their
    /// defaults. A file without a `[fusion]` table is refused (a misspelt section name would
    /// otherwise leave every default in place unnoticed).
    pub fn parse(text: &str, path: &Path) -> Result<EifParams, ConfigError> {
        let file: File = toml::from_str(text).map_err(|source| ConfigError::Parse { path: path.into(), source })?;
        let p = file.fusion.ok_or_else(|| ConfigError::Invalid { path: path.into(), message: "no [fusion] section (the filter parameters; see config/fusion.toml)".into() })?;
        if p.ahrs_correlation_s < p.ahrs_interval_s {
            return Err(ConfigError::Invalid {
                path: path.into(),
                message: format!("fusion.ahrs_correlation_s = {} is below fusion.ahrs_interval_s = {}: the AHRS error cannot decorrelate faster than it is sampled", p.ahrs_correlation_s, p.ahrs_interval_s),
            });
        }
        Ok(p)
    }

    pub fn load(path: &Path) -> Result<EifParams, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.into(), source })?;
        EifParams::parse(&text, path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<EifParams, String> {
        EifParams::parse(text, Path::new("f.toml")).map_err(|e| format!("{e}"))
    }

    #[test]
    fn the_documented_file_holds_the_built_in_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/fusion.toml");
        let p = EifParams::load(&path).unwrap();
        let d = EifParams::default();
        // The file writes datasheet units' conversions out to a few digits.
        let a = serde_json::to_value(&p).unwrap();
        let b = serde_json::to_value(&d).unwrap();
        for (k, v) in b.as_object().unwrap() {
            let (x, y) = (a[k].as_f64().unwrap(), v.as_f64().unwrap());
            assert!((x - y).abs() <= 1e-6 * y.abs(), "config/fusion.toml {k} = {x}, built-in {y}");
        }
        assert_eq!(a.as_object().unwrap().len(), b.as_object().unwrap().len());
    }

    #[test]
    fn a_file_lays_its_keys_over_the_sessions_defaults() {
        let base = EifParams::unknown_sensors();
        let p = EifParams::parse_over("[fusion]\ngnss_tau_float_s = 45.0\n", Path::new("f.toml"), &base).unwrap();
        assert_eq!(p, EifParams { gnss_tau_float_s: 45.0, ..base.clone() });
        assert_ne!(p.gyro_noise, EifParams::default().gyro_noise, "the unknown IMU's keys are kept, not the MTi-300's");
        assert!(EifParams::parse_over("[fusion]\ngnss_tau_flaot_s = 45.0\n", Path::new("f.toml"), &base).is_err());
        assert_eq!(fusion_keys("[fusion]\na = 1\n[other]\nb = 2\n"), ["a"]);
        assert_eq!(SensorClass::of_imu_kind("sim-mti300"), SensorClass::Box);
        assert_eq!(SensorClass::of_imu_kind("mti300"), SensorClass::Box);
        assert_eq!(SensorClass::of_imu_kind("ros-imu"), SensorClass::Unknown);
    }

    #[test]
    fn keys_not_given_keep_their_defaults_and_other_sections_are_left_alone() {
        let p = parse("data_root = 'x'\n[batch]\nstages = ['fuse']\n[fusion]\ngnss_tau_float_s = 45.0\n").unwrap();
        assert_eq!(p.gnss_tau_float_s, 45.0);
        assert_eq!(EifParams { gnss_tau_float_s: 30.0, ..p }, EifParams::default());
    }

    #[test]
    fn an_unknown_key_a_wrong_type_or_a_bad_value_names_the_file_the_line_and_the_key() {
        let e = parse("[fusion]\ngyro_noise = 1e-4\ngnss_tau_flaot_s = 45.0\n").unwrap_err();
        assert!(e.starts_with("f.toml: ") && e.contains("line 3") && e.contains("gnss_tau_flaot_s"), "{e}");
        let e = parse("[fusion]\n\nbias_tau_s = \"300\"\n").unwrap_err();
        assert!(e.contains("line 3") && e.contains("bias_tau_s") || e.contains("line 3") && e.contains("string"), "{e}");
        let e = parse("[fusion]\ngyro_noise = 1e-4\nt265_noise_floor = -0.005\n").unwrap_err();
        assert!(e.contains("line 3") && e.contains("above zero"), "{e}");
        let e = parse("[fusion]\ngnss_white_fraction = 1.5\n").unwrap_err();
        assert!(e.contains("line 2") && e.contains("at most 1"), "{e}");
        let e = parse("[fusoin]\ngyro_noise = 1e-4\n").unwrap_err();
        assert!(e.contains("no [fusion] section"), "{e}");
        let e = parse("[fusion]\nahrs_interval_s = 5.0\nahrs_correlation_s = 2.0\n").unwrap_err();
        assert!(e.contains("ahrs_correlation_s"), "{e}");
    }
}
