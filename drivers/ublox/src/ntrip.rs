//! RTK correction sources: an NTRIP client (v1 / v2 over TCP) and a serial link, both RTCM3-framed and
//! CRC-checked before anything is forwarded to the receiver.

use std::io::{self, Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

use serde::Deserialize;

use crate::frame::Frame;
use crate::rtcm3::{CorrectionStats, Rtcm3Framer};

#[derive(Debug, thiserror::Error)]
pub enum CorrectionError {
    #[error("NTRIP caster {caster}: {reason}")]
    Caster { caster: String, reason: String },
    #[error("correction link I/O: {0}")]
    Io(#[from] io::Error),
}

/// A CRC-checked RTCM3 frame with the instant its last byte was read from the link.
#[derive(Debug, Clone)]
pub struct CorrectionFrame {
    pub frame: Frame,
    pub read_at: Instant,
}

/// Anything that yields RTCM3 correction frames.
pub trait CorrectionSource {
    /// Read what is available (waits at most the link's read timeout). Link drops are handled inside
    /// (reconnect with back-off); only unrecoverable errors come back.
    fn poll(&mut self) -> Result<Vec<CorrectionFrame>, CorrectionError>;
    fn stats(&self) -> CorrectionStats;
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
pub enum NtripVersion {
    #[serde(rename = "1")]
    V1,
    #[default]
    #[serde(rename = "2")]
    V2,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NtripConfig {
    pub host: String,
    #[serde(default = "default_port")]
    pub port: u16,
    pub mountpoint: String,
    #[serde(default)]
    pub username: Option<String>,
    #[serde(default)]
    pub password: Option<String>,
    #[serde(default)]
    pub version: NtripVersion,
    /// Send the latest GGA (set with `set_gga`) this often (s); None: never (not needed unless VRS).
    #[serde(default)]
    pub gga_interval_s: Option<f64>,
    #[serde(default = "default_timeout")]
    pub read_timeout_s: f64,
    #[serde(default = "default_backoff_min")]
    pub backoff_min_s: f64,
    #[serde(default = "default_backoff_max")]
    pub backoff_max_s: f64,
}

fn default_port() -> u16 {
    2101
}
fn default_timeout() -> f64 {
    0.2
}
fn default_backoff_min() -> f64 {
    0.5
}
fn default_backoff_max() -> f64 {
    30.0
}

/// Base64 (RFC 4648) for the Basic authorisation header.
pub fn base64(data: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::new();
    for c in data.chunks(3) {
        let n = (c[0] as u32) << 16 | (*c.get(1).unwrap_or(&0) as u32) << 8 | *c.get(2).unwrap_or(&0) as u32;
        for i in 0..4 {
            if i <= c.len() {
                out.push(A[(n >> (18 - 6 * i) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

/// HTTP chunked transfer decoding (NTRIP v2 casters may use it).
#[derive(Debug, Default)]
struct Dechunker {
    remaining: usize,
    header: Vec<u8>,
    /// After a chunk's data: skip its CRLF.
    skip_crlf: usize,
}

impl Dechunker {
    fn push(&mut self, mut data: &[u8], out: &mut Vec<u8>) -> Result<(), String> {
        while !data.is_empty() {
            if self.skip_crlf > 0 {
                self.skip_crlf -= 1;
                data = &data[1..];
            } else if self.remaining > 0 {
                let n = self.remaining.min(data.len());
                out.extend_from_slice(&data[..n]);
                self.remaining -= n;
                data = &data[n..];
                if self.remaining == 0 {
                    self.skip_crlf = 2;
                }
            } else {
                let b = data[0];
                data = &data[1..];
                if b == b'\n' {
                    let line = String::from_utf8_lossy(&self.header).trim().to_string();
                    self.header.clear();
                    let size = line.split(';').next().unwrap_or("");
                    self.remaining = usize::from_str_radix(size, 16).map_err(|_| format!("bad chunk size line `{line}`"))?;
                    if self.remaining == 0 {
                        return Err("chunked stream ended (zero-size chunk)".into());
                    }
                } else if self.header.len() > 64 {
                    return Err("chunk size line too long".into());
                } else {
                    self.header.push(b);
                }
            }
        }
        Ok(())
    }
}

struct Connection {
    stream: TcpStream,
    chunked: Option<Dechunker>,
    last_gga: Instant,
}

/// NTRIP client with reconnect and exponential back-off.
pub struct NtripClient {
    config: NtripConfig,
    conn: Option<Connection>,
    framer: Rtcm3Framer,
    backoff: Duration,
    next_attempt: Instant,
    gga: Option<String>,
    connects: u64,
}

impl NtripClient {
    pub fn new(config: NtripConfig) -> Self {
        let backoff = Duration::from_secs_f64(config.backoff_min_s);
        Self { config, conn: None, framer: Rtcm3Framer::new(), backoff, next_attempt: Instant::now(), gga: None, connects: 0 }
    }

    fn caster(&self) -> String {
        format!("{}:{}/{}", self.config.host, self.config.port, self.config.mountpoint)
    }

    /// Latest position as a GGA sentence (with `$`, without CR LF) for upload.
    pub fn set_gga(&mut self, sentence: &str) {
        self.gga = Some(sentence.trim_end().to_string());
    }

    pub fn is_connected(&self) -> bool {
        self.conn.is_some()
    }

    pub fn connects(&self) -> u64 {
        self.connects
    }

    /// Note an RXM-RTCM confirmation (for the statistics).
    pub fn note_rxm_rtcm(&mut self, crc_failed: bool) {
        self.framer.note_rxm_rtcm(crc_failed);
    }

    fn request(&self) -> String {
        let c = &self.config;
        let mut r = match c.version {
            NtripVersion::V1 => format!("GET /{} HTTP/1.0\r\nUser-Agent: NTRIP sensorbox-ublox/0.1\r\n", c.mountpoint),
            NtripVersion::V2 => format!(
                "GET /{} HTTP/1.1\r\nHost: {}:{}\r\nNtrip-Version: Ntrip/2.0\r\nUser-Agent: NTRIP sensorbox-ublox/0.1\r\nConnection: close\r\n",
                c.mountpoint, c.host, c.port
            ),
        };
        if let Some(user) = &c.username {
            let cred = format!("{}:{}", user, c.password.as_deref().unwrap_or(""));
            r.push_str(&format!("Authorization: Basic {}\r\n", base64(cred.as_bytes())));
        }
        if let (NtripVersion::V2, Some(gga), Some(_)) = (c.version, &self.gga, c.gga_interval_s) {
            r.push_str(&format!("Ntrip-GGA: {gga}\r\n"));
        }
        r.push_str("\r\n");
        r
    }

    /// Connect, send the request and read the response header. Returns leftover body bytes.
    fn connect(&mut self) -> Result<(Connection, Vec<u8>), String> {
        let c = &self.config;
        let addr = (c.host.as_str(), c.port)
            .to_socket_addrs()
            .map_err(|e| format!("resolve: {e}"))?
            .next()
            .ok_or("host resolves to no address")?;
        let mut stream = TcpStream::connect_timeout(&addr, Duration::from_secs(5)).map_err(|e| format!("connect: {e}"))?;
        stream.set_nodelay(true).ok();
        stream.set_read_timeout(Some(Duration::from_secs(5))).map_err(|e| e.to_string())?;
        stream.write_all(self.request().as_bytes()).map_err(|e| format!("send request: {e}"))?;
        let mut head = Vec::new();
        let mut buf = [0u8; 1024];
        let header_end = loop {
            let n = stream.read(&mut buf).map_err(|e| format!("read response: {e}"))?;
            if n == 0 {
                return Err(format!("closed before a response ({} bytes: {:?})", head.len(), String::from_utf8_lossy(&head)));
            }
            head.extend_from_slice(&buf[..n]);
            // v1 casters answer `ICY 200 OK\r\n` and may start data right after one CRLF.
            if head.starts_with(b"ICY 200 OK\r\n") {
                let end = if head.len() >= 14 && &head[12..14] == b"\r\n" { 14 } else { 12 };
                break end;
            }
            if let Some(p) = head.windows(4).position(|w| w == b"\r\n\r\n") {
                break p + 4;
            }
            if head.len() > 8192 {
                return Err("response header larger than 8 KiB".into());
            }
        };
        let header = String::from_utf8_lossy(&head[..header_end]).to_string();
        let status = header.lines().next().unwrap_or("").to_string();
        let ok = status.starts_with("ICY 200") || (status.starts_with("HTTP/1.") && status.contains(" 200"));
        if !ok {
            return Err(if status.contains("401") {
                format!("unauthorised (`{status}`): check username/password")
            } else if status.starts_with("SOURCETABLE") {
                "mountpoint not found (caster sent its source table)".to_string()
            } else {
                format!("refused: `{status}`")
            });
        }
        let chunked = header.to_ascii_lowercase().contains("transfer-encoding: chunked").then(Dechunker::default);
        stream.set_read_timeout(Some(Duration::from_secs_f64(c.read_timeout_s.max(0.001)))).map_err(|e| e.to_string())?;
        tracing::info!(caster = %self.caster(), %status, "NTRIP connected");
        let rest = head[header_end..].to_vec();
        Ok((Connection { stream, chunked, last_gga: Instant::now() - Duration::from_secs(3600) }, rest))
    }

    fn drop_connection(&mut self, why: &str) {
        tracing::warn!(caster = %self.caster(), why, backoff_s = self.backoff.as_secs_f64(), "NTRIP link down, reconnecting");
        self.conn = None;
        self.framer.discard_partial();
        self.next_attempt = Instant::now() + self.backoff;
        self.backoff = (self.backoff * 2).min(Duration::from_secs_f64(self.config.backoff_max_s));
    }

    fn body(&mut self, raw: &[u8], read_at: Instant, out: &mut Vec<CorrectionFrame>) -> Result<(), String> {
        let mut plain = Vec::new();
        let data = match self.conn.as_mut().and_then(|c| c.chunked.as_mut()) {
            Some(d) => {
                d.push(raw, &mut plain)?;
                &plain[..]
            }
            None => raw,
        };
        out.extend(self.framer.push(data).into_iter().map(|frame| CorrectionFrame { frame, read_at }));
        Ok(())
    }
}

impl CorrectionSource for NtripClient {
    fn poll(&mut self) -> Result<Vec<CorrectionFrame>, CorrectionError> {
        let mut out = Vec::new();
        if self.conn.is_none() {
            if Instant::now() < self.next_attempt {
                std::thread::sleep(Duration::from_secs_f64(self.config.read_timeout_s).min(self.next_attempt - Instant::now()));
                return Ok(out);
            }
            match self.connect() {
                Ok((conn, rest)) => {
                    self.conn = Some(conn);
                    self.connects += 1;
                    if self.connects > 1 {
                        self.framer.note_reconnect();
                    }
                    self.backoff = Duration::from_secs_f64(self.config.backoff_min_s);
                    if let Err(e) = self.body(&rest, Instant::now(), &mut out) {
                        self.drop_connection(&e);
                    }
                }
                Err(reason) => {
                    self.drop_connection(&reason);
                    return Ok(out);
                }
            }
        }
        // GGA upload in-stream (v1 and v2 casters both read it from the socket).
        if let (Some(interval), Some(gga)) = (self.config.gga_interval_s, self.gga.clone()) {
            if let Some(conn) = self.conn.as_mut() {
                if conn.last_gga.elapsed().as_secs_f64() >= interval {
                    conn.last_gga = Instant::now();
                    if let Err(e) = conn.stream.write_all(format!("{gga}\r\n").as_bytes()) {
                        self.drop_connection(&format!("GGA upload: {e}"));
                        return Ok(out);
                    }
                }
            }
        }
        let mut buf = [0u8; 4096];
        let Some(conn) = self.conn.as_mut() else { return Ok(out) };
        match conn.stream.read(&mut buf) {
            Ok(0) => self.drop_connection("caster closed the connection"),
            Ok(n) => {
                let read_at = Instant::now();
                if let Err(e) = self.body(&buf[..n], read_at, &mut out) {
                    self.drop_connection(&e);
                }
            }
            Err(e) if matches!(e.kind(), io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut | io::ErrorKind::Interrupted) => {}
            Err(e) => self.drop_connection(&e.to_string()),
        }
        Ok(out)
    }

    fn stats(&self) -> CorrectionStats {
        self.framer.stats()
    }
}

/// Corrections from a serial link (the base's radio) or any reader with a read timeout.
pub struct SerialCorrections<R: Read> {
    port: R,
    framer: Rtcm3Framer,
}

impl<R: Read> SerialCorrections<R> {
    pub fn new(port: R) -> Self {
        Self { port, framer: Rtcm3Framer::new() }
    }
}

impl<R: Read> CorrectionSource for SerialCorrections<R> {
    fn poll(&mut self) -> Result<Vec<CorrectionFrame>, CorrectionError> {
        let mut buf = [0u8; 4096];
        match self.port.read(&mut buf) {
            Ok(0) => Err(CorrectionError::Io(io::Error::new(io::ErrorKind::UnexpectedEof, "correction link closed"))),
            Ok(n) => {
                let read_at = Instant::now();
                Ok(self.framer.push(&buf[..n]).into_iter().map(|frame| CorrectionFrame { frame, read_at }).collect())
            }
            Err(e) if matches!(e.kind(), io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut | io::ErrorKind::Interrupted) => {
                Ok(Vec::new())
            }
            Err(e) => Err(e.into()),
        }
    }
    fn stats(&self) -> CorrectionStats {
        self.framer.stats()
    }
}

/// Write CRC-checked frames to the receiver; returns the per-frame latency from link read to write done.
pub fn forward(frames: &[CorrectionFrame], receiver: &mut impl Write) -> io::Result<Vec<Duration>> {
    let mut lat = Vec::with_capacity(frames.len());
    for f in frames {
        receiver.write_all(&f.frame.bytes)?;
        receiver.flush()?;
        lat.push(f.read_at.elapsed());
    }
    Ok(lat)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_rfc4648_vectors() {
        assert_eq!(base64(b""), "");
        assert_eq!(base64(b"f"), "Zg==");
        assert_eq!(base64(b"fo"), "Zm8=");
        assert_eq!(base64(b"foobar"), "Zm9vYmFy");
        assert_eq!(base64(b"user:pass"), "dXNlcjpwYXNz");
    }

    #[test]
    fn dechunk_split_anywhere() {
        let wire = b"5\r\nhello\r\n3;ext\r\nabc\r\n";
        for cut in 0..wire.len() {
            let mut d = Dechunker::default();
            let mut out = Vec::new();
            d.push(&wire[..cut], &mut out).unwrap();
            d.push(&wire[cut..], &mut out).unwrap();
            assert_eq!(out, b"helloabc");
        }
        assert!(Dechunker::default().push(b"zz\r\n", &mut Vec::new()).is_err());
    }
}
