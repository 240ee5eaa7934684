//! NMEA 0183 as a diagnostic stream, decoded with the `nmea` crate into SI-unit JSON.

use chrono::{Datelike, Timelike};
use serde::Serialize;
use serde_json::{json, Value};

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("NMEA {sentence_type} at stream offset {offset}: {reason}")]
pub struct NmeaDecodeError {
    pub sentence_type: String,
    pub offset: u64,
    pub reason: String,
}

/// f32 from the `nmea` crate back to the decimal it was written as (the crate parses into f32).
fn f32_decimal(x: f32) -> f64 {
    format!("{x}").parse().unwrap_or(x as f64)
}

fn opt_f32(x: Option<f32>) -> Value {
    x.map(f32_decimal).map(Value::from).unwrap_or(Value::Null)
}

fn seconds_of_day(t: &chrono::NaiveTime) -> f64 {
    t.num_seconds_from_midnight() as f64 + t.nanosecond() as f64 * 1e-9
}

fn quality(fix: Option<nmea::sentences::FixType>) -> Value {
    use nmea::sentences::FixType as F;
    match fix {
        None => Value::Null,
        Some(f) => Value::from(match f {
            F::Invalid => 0,
            F::Gps => 1,
            F::DGps => 2,
            F::Pps => 3,
            F::Rtk => 4,
            F::FloatRtk => 5,
            F::Estimated => 6,
            F::Manual => 7,
            F::Simulation => 8,
        }),
    }
}

/// Sentence formatter (`GGA`) and talker (`GN`) of a `$ttsss,...` sentence.
pub fn sentence_type(sentence: &str) -> (&str, &str) {
    let addr = sentence.trim_start_matches('$').split(',').next().unwrap_or("");
    if addr.starts_with('P') {
        return ("P", addr); // proprietary (PUBX, ...)
    }
    if addr.len() >= 5 && addr.is_char_boundary(2) {
        (&addr[..2], &addr[2..])
    } else {
        ("", addr)
    }
}

/// A GGA position for epoch comparisons.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GgaFix {
    pub time_of_day: Option<f64>,
    pub lat: Option<f64>,
    pub lon: Option<f64>,
    pub h_msl: Option<f64>,
    pub geoid_sep: Option<f64>,
    pub quality: Option<u8>,
    pub num_sv: Option<u32>,
}

/// Parse a GGA sentence (None if the sentence is not GGA).
pub fn parse_gga(sentence: &str) -> Option<Result<GgaFix, String>> {
    if sentence_type(sentence).1 != "GGA" {
        return None;
    }
    Some(match nmea::parse_str(sentence) {
        Ok(nmea::ParseResult::GGA(g)) => Ok(GgaFix {
            time_of_day: g.fix_time.as_ref().map(seconds_of_day),
            lat: g.latitude,
            lon: g.longitude,
            h_msl: g.altitude.map(f32_decimal),
            geoid_sep: g.geoid_separation.map(f32_decimal),
            quality: quality(g.fix_type).as_u64().map(|q| q as u8),
            num_sv: g.fix_satellites,
        }),
        Ok(_) => Err("not parsed as GGA".into()),
        Err(e) => Err(format!("{e:?}")),
    })
}

/// Decode one NMEA sentence (text without CR/LF) into JSON with `msg` = sentence formatter.
pub fn decode_nmea_json(sentence: &str, offset: u64) -> Result<Value, NmeaDecodeError> {
    let (talker, kind) = sentence_type(sentence);
    let err = |reason: String| NmeaDecodeError { sentence_type: kind.to_string(), offset, reason };
    let parsed = nmea::parse_str(sentence).map_err(|e| err(format!("{e:?}")))?;
    let mut v = match parsed {
        nmea::ParseResult::GGA(g) => json!({
            "time_of_day": g.fix_time.as_ref().map(seconds_of_day),
            "lat": g.latitude, "lon": g.longitude,
            "fix_quality": quality(g.fix_type),
            "num_sv": g.fix_satellites, "hdop": opt_f32(g.hdop),
            "h_msl": opt_f32(g.altitude), "geoid_sep": opt_f32(g.geoid_separation),
            "height": match (g.altitude, g.geoid_separation) {
                (Some(a), Some(s)) => Value::from(f32_decimal(a) + f32_decimal(s)),
                _ => Value::Null,
            },
        }),
        nmea::ParseResult::RMC(r) => json!({
            "time_of_day": r.fix_time.as_ref().map(seconds_of_day),
            "date": r.fix_date.map(|d| format!("{:04}-{:02}-{:02}", d.year(), d.month(), d.day())),
            "valid": !format!("{:?}", r.status_of_fix).contains("Invalid"),
            "lat": r.lat, "lon": r.lon,
            // knots -> m/s
            "speed": r.speed_over_ground.map(|k| f32_decimal(k) * 1852.0 / 3600.0),
            "course": opt_f32(r.true_course),
            "faa_mode": r.faa_mode.map(|m| format!("{m:?}")),
        }),
        nmea::ParseResult::GST(g) => json!({
            "time_of_day": g.time.as_ref().map(seconds_of_day),
            "rms_sd": opt_f32(g.rms_sd), "lat_sd": opt_f32(g.lat_sd),
            "lon_sd": opt_f32(g.long_sd), "alt_sd": opt_f32(g.alt_sd),
        }),
        nmea::ParseResult::GSA(g) => json!({
            "mode": format!("{:?}", g.mode2),
            "prns": g.fix_sats_prn.iter().collect::<Vec<_>>(),
            "pdop": opt_f32(g.pdop), "hdop": opt_f32(g.hdop), "vdop": opt_f32(g.vdop),
        }),
        nmea::ParseResult::GSV(g) => json!({
            "gnss": format!("{:?}", g.gnss_type),
            "number_of_sentences": g.number_of_sentences, "sentence_num": g.sentence_num,
            "sats_in_view": g.sats_in_view,
        }),
        nmea::ParseResult::VTG(t) => json!({
            "course": opt_f32(t.true_course),
            "speed": t.speed_over_ground.map(|k| f32_decimal(k) * 1852.0 / 3600.0),
        }),
        nmea::ParseResult::GLL(l) => json!({
            "time_of_day": l.fix_time.as_ref().map(seconds_of_day),
            "lat": l.latitude, "lon": l.longitude, "valid": l.valid,
        }),
        nmea::ParseResult::ZDA(z) => json!({
            "time_of_day": z.utc_time.as_ref().map(seconds_of_day),
            "day": z.day, "month": z.month, "year": z.year,
        }),
        nmea::ParseResult::TXT(t) => json!({
            "count": t.count, "seq": t.seq, "text_ident": t.text_ident, "text": t.text.as_str(),
        }),
        nmea::ParseResult::Unsupported(_) => json!({ "unsupported": true, "sentence": sentence }),
        other => json!({ "debug": format!("{other:?}") }),
    };
    if let Value::Object(map) = &mut v {
        map.insert("msg".into(), Value::from(kind));
        map.insert("talker".into(), Value::from(talker));
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gga_fields_in_si() {
        let s = "$GNGGA,003956.00,4552.65403,S,17030.00668,E,1,12,0.64,14.2,M,1.8,M,,*56";
        let v = decode_nmea_json(s, 0).unwrap();
        assert_eq!(v["msg"], "GGA");
        assert_eq!(v["talker"], "GN");
        assert_eq!(v["h_msl"], 14.2);
        assert_eq!(v["num_sv"], 12);
        assert!((v["lat"].as_f64().unwrap() + 45.877567167).abs() < 1e-9);
        assert_eq!(v["time_of_day"], 2396.0);
    }

    #[test]
    fn garbage_sentence_is_error() {
        let e = decode_nmea_json("$GNGGA,xx,yy", 42).unwrap_err();
        assert_eq!(e.offset, 42);
        assert_eq!(e.sentence_type, "GGA");
    }
}
