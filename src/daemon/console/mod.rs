//! The web console: an HTTP/1.1 server inside the daemon (std `TcpListener`, one thread per
//! connection, at most `MAX_CONNECTIONS`) serving a page embedded in the binary. The page
//! drives the daemon through the control protocol: `POST /api/control` takes the same request
//! object as a line on the control socket and answers with the same reply, through the same
//! dispatch (`control::execute`). Besides it: thumbnails, tracks and the disk estimate
//! (`preview`). Access rules (docs/console.md): with a `[console] token`, every command that
//! acts on the box needs `Authorization: Bearer <token>`, and so do the views unless
//! `open_views`; a refusal is logged with the peer's address.

pub mod http;
pub mod preview;

use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use serde_json::{json, Value};
use tracing::{debug, warn};

use super::control::{self, Dispatch};
use super::core::Daemon;
use http::{read_request, write_response, ReadError, Request};
use preview::Preview;

const INDEX_HTML: &str = include_str!("assets/index.html");
const APP_JS: &str = include_str!("assets/app.js");
const STYLE_CSS: &str = include_str!("assets/style.css");

/// Browsers open about six connections per page; this leaves room for several phones.
const MAX_CONNECTIONS: usize = 48;
/// An idle keep-alive connection is closed after this long.
const IDLE: Duration = Duration::from_secs(20);

/// Niceness of every viewer thread (console, preview, Foxglove): on a busy box the scheduler
/// serves the devices and writers first, and a viewer gets late frames instead.
pub const VIEWER_NICE: i32 = 10;

/// Lowers the calling thread's priority to `VIEWER_NICE`.
pub fn lower_thread_priority() {
    // SAFETY: setpriority on this thread's own id; failure only leaves the default.
    unsafe { libc::setpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t, VIEWER_NICE) };
}

#[derive(Debug, thiserror::Error)]
#[error("web console {addr}: {source}")]
pub struct ConsoleError {
    addr: String,
    source: std::io::Error,
}

pub struct Console {
    daemon: Arc<Daemon>,
    preview: Arc<Preview>,
    connections: AtomicUsize,
}

/// Binds the console's address (config `[console] bind`).
pub fn bind(addr: SocketAddr) -> Result<TcpListener, ConsoleError> {
    TcpListener::bind(addr).map_err(|source| ConsoleError { addr: addr.to_string(), source })
}

/// Serves the console on `listener` (runs until the process ends).
pub fn serve(listener: TcpListener, daemon: Arc<Daemon>) {
    let preview = Preview::new(daemon.clone());
    preview.spawn();
    let console = Arc::new(Console { daemon, preview, connections: AtomicUsize::new(0) });
    lower_thread_priority();
    for conn in listener.incoming() {
        match conn {
            Ok(stream) => {
                let c = console.clone();
                if c.connections.fetch_add(1, Ordering::SeqCst) >= MAX_CONNECTIONS {
                    c.connections.fetch_sub(1, Ordering::SeqCst);
                    let mut s = stream;
                    let _ = s.set_write_timeout(Some(Duration::from_secs(1)));
                    let _ = write_response(&mut s, 503, "application/json", br#"{"class":"ERROR","message":"too many console connections"}"#, false, &[]);
                    continue;
                }
                let spawned = std::thread::Builder::new().name("console-http".into()).spawn(move || {
                    lower_thread_priority();
                    c.connection(stream);
                    c.connections.fetch_sub(1, Ordering::SeqCst);
                });
                if spawned.is_err() {
                    console.connections.fetch_sub(1, Ordering::SeqCst);
                }
            }
            Err(e) => warn!("console accept failed: {e}"),
        }
    }
}

/// Constant-time comparison: the time a refusal takes says nothing about the token.
fn same_secret(a: &str, b: &str) -> bool {
    let (a, b) = (a.as_bytes(), b.as_bytes());
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Why a request is refused: status and message.
type Refusal = (u16, String);

/// The access rule: with a token configured, commands that act need it, and views need it
/// unless `open_views`; without one (loopback only, the config ensures) everything is open.
fn check_access(c: &crate::config::ConsoleConfig, read_only: bool, presented: Option<&str>, what: &str) -> Result<(), Refusal> {
    let Some(token) = c.token.as_deref() else { return Ok(()) };
    if read_only && c.open_views {
        return Ok(());
    }
    match presented {
        Some(t) if same_secret(t, token) => Ok(()),
        Some(_) => Err((403, format!("{what}: wrong token (refused and logged); use the token of [console] token in the daemon's config"))),
        None => Err((401, format!("{what} needs the console token ([console] token in the daemon's config), sent as Authorization: Bearer <token>"))),
    }
}

struct Reply {
    status: u16,
    content_type: &'static str,
    body: Vec<u8>,
    extra: Vec<(&'static str, String)>,
}

impl Reply {
    fn json(status: u16, v: &Value) -> Reply {
        Reply { status, content_type: "application/json", body: serde_json::to_vec(v).unwrap(), extra: Vec::new() }
    }
    fn error(status: u16, message: &str) -> Reply {
        Reply::json(status, &json!({"class": "ERROR", "message": message}))
    }
    fn asset(content_type: &'static str, text: &'static str) -> Reply {
        Reply { status: 200, content_type, body: text.as_bytes().to_vec(), extra: Vec::new() }
    }
}

impl Console {
    fn connection(&self, mut stream: TcpStream) {
        let peer = stream.peer_addr().map(|a| a.to_string()).unwrap_or_else(|_| "?".into());
        let _ = stream.set_read_timeout(Some(IDLE));
        let _ = stream.set_write_timeout(Some(Duration::from_secs(10)));
        let _ = stream.set_nodelay(true);
        debug!(peer, "console connection");
        let mut buf = Vec::new();
        loop {
            let (req, body) = match read_request(&mut stream, &mut buf) {
                Ok(Some(r)) => r,
                Ok(None) => return,
                Err(ReadError::Http(e)) => {
                    warn!(peer, "console: bad request: {e}");
                    let _ = write_response(&mut stream, e.status(), "application/json", &serde_json::to_vec(&json!({"class": "ERROR", "message": e.to_string()})).unwrap(), false, &[]);
                    return;
                }
                Err(_) => return,
            };
            let reply = self.route(&req, &body, &peer);
            let extra: Vec<(&str, &str)> = reply.extra.iter().map(|(k, v)| (*k, v.as_str())).collect();
            if write_response(&mut stream, reply.status, reply.content_type, &reply.body, req.keep_alive, &extra).is_err() || !req.keep_alive {
                return;
            }
        }
    }

    /// Checks the token for a command (`read_only`: a view) per the config; logs a refusal.
    fn authorize(&self, req: &Request, read_only: bool, peer: &str, what: &str) -> Result<(), Refusal> {
        let r = check_access(&self.daemon.config.console, read_only, req.bearer(), what);
        if let Err((status, _)) = &r {
            warn!(peer, what, "console: refused, {}", if *status == 401 { "no token" } else { "wrong token" });
        }
        r
    }

    fn route(&self, req: &Request, body: &[u8], peer: &str) -> Reply {
        let get = req.method == "GET";
        match (req.method.as_str(), req.path.as_str()) {
            (_, "/" | "/index.html") if get => Reply::asset("text/html; charset=utf-8", INDEX_HTML),
            (_, "/app.js") if get => Reply::asset("text/javascript; charset=utf-8", APP_JS),
            (_, "/style.css") if get => Reply::asset("text/css; charset=utf-8", STYLE_CSS),
            // What the page needs to know before it asks anything.
            (_, "/api/access") if get => {
                let c = &self.daemon.config.console;
                Reply::json(200, &json!({"token_set": c.token.is_some(), "open_views": c.open_views, "preview_hz": c.preview_hz}))
            }
            ("POST", "/api/control") => self.control(req, body, peer),
            (_, "/api/thumbs") if get => self.view(req, peer, "thumbnails", || Reply::json(200, &self.preview.thumbs_json())),
            (_, "/api/track") if get => self.view(req, peer, "track", || Reply::json(200, &self.preview.track_json())),
            (_, "/api/disk") if get => self.view(req, peer, "disk", || Reply::json(200, &self.preview.disk_json())),
            (_, p) if get && p.starts_with("/api/thumb/") => {
                let topic = &p["/api/thumb".len()..];
                self.view(req, peer, "thumbnail", || match self.preview.thumb(topic) {
                    Some(t) => Reply { status: 200, content_type: "image/png", body: t.png.to_vec(), extra: vec![("X-Thumb-Seq", t.seq.to_string()), ("X-Thumb-Stamp", t.stamp_ns.to_string())] },
                    None => Reply::error(404, &format!("no thumbnail of {topic} (yet)")),
                })
            }
            (_, "/" | "/index.html" | "/app.js" | "/style.css" | "/api/access" | "/api/thumbs" | "/api/track" | "/api/disk" | "/api/control") => Reply::error(405, &format!("{} {}: method not allowed", req.method, req.path)),
            _ => Reply::error(404, &format!("{}: no such page", req.path)),
        }
    }

    fn view(&self, req: &Request, peer: &str, what: &str, f: impl FnOnce() -> Reply) -> Reply {
        match self.authorize(req, true, peer, what) {
            Ok(()) => f(),
            Err((status, m)) => Reply::error(status, &m),
        }
    }

    /// The control protocol over HTTP: same request, same dispatch, same reply.
    fn control(&self, req: &Request, body: &[u8], peer: &str) -> Reply {
        let request = match control::parse_request(body) {
            Ok(r) => r,
            Err(e) => return Reply::json(400, &e),
        };
        let cmd = control::command_of(&request).to_string();
        if let Err((status, m)) = self.authorize(req, control::is_read_only(&cmd), peer, &format!("{cmd:?}")) {
            return Reply::json(status, &json!({"class": "ERROR", "cmd": cmd, "message": m}));
        }
        let who = format!("console {peer}");
        match control::execute(&self.daemon, &request, &who) {
            Dispatch::Reply(r) => Reply::json(200, &r),
            Dispatch::Watch => Reply::json(400, &json!({"class": "ERROR", "cmd": "watch", "message": "watch streams events and needs a connection that stays open: use the control socket (sensorbox ctl watch)"})),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn secrets_compare_by_content_and_length() {
        assert!(same_secret("vineyard-7", "vineyard-7"));
        assert!(!same_secret("vineyard-7", "vineyard-8"));
        assert!(!same_secret("vineyard-7", "vineyard-77"));
        assert!(!same_secret("", "x"));
    }

    #[test]
    fn access_rules_follow_the_config() {
        let mut c = crate::config::ConsoleConfig::default();
        // No token (loopback): everything open.
        assert!(check_access(&c, false, None, "start").is_ok());
        c.token = Some("vineyard-7".into());
        assert_eq!(check_access(&c, false, None, "start").unwrap_err().0, 401);
        assert_eq!(check_access(&c, false, Some("vineyard-8"), "start").unwrap_err().0, 403);
        assert!(check_access(&c, false, Some("vineyard-7"), "start").is_ok());
        // Views: open by default, closed with open_views = false.
        assert!(check_access(&c, true, None, "status").is_ok());
        c.open_views = false;
        assert_eq!(check_access(&c, true, None, "status").unwrap_err().0, 401);
        assert_eq!(check_access(&c, true, Some("x"), "status").unwrap_err().0, 403);
        assert!(check_access(&c, true, Some("vineyard-7"), "status").is_ok());
    }

    #[test]
    fn the_embedded_page_uses_only_embedded_assets() {
        // No framework, no network: every script and stylesheet the page loads is one we serve.
        for l in INDEX_HTML.lines().filter(|l| l.contains("src=") || l.contains("href=")) {
            assert!(!l.contains("http://") && !l.contains("https://") && !l.contains("//cdn"), "{l}");
        }
        assert!(INDEX_HTML.contains("app.js") && INDEX_HTML.contains("style.css"));
        assert!(APP_JS.contains("/api/control"));
    }
}
