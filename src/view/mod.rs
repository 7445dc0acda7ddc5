//! The live view (`capture|replay --view [ADDR]`, `kinectd view`): a page
//! that shows a session's map, path and tracking while it runs.
//!
//! - [`hub`]: the events a session publishes ([`crate::events`]), sent on to
//!   every watcher, with the snapshot a late joiner gets first;
//! - [`http`]: `GET /` (the page) and `GET /events` (Server-Sent Events);
//! - [`page`]: the page itself, its script and style inside the binary.
//!
//! A session publishes through its status sink ([`ViewSink`]); the view
//! never reaches into registration. Loopback addresses are open to this
//! machine's users; any other needs the random token printed in the URL.

pub mod http;
pub mod hub;
pub mod page;

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use self::hub::{Hub, HubLimits};
use crate::events::Event;
use crate::progress::{Status, StatusSink};

/// Where the view listens unless told otherwise.
pub const DEFAULT_ADDR: SocketAddr = SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), 8077);

/// `[view]`: the live view's server.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ViewConfig {
    /// Event streams and page requests served at once; more get 503.
    pub max_clients: usize,
    /// A viewer that does not take an event within this is dropped.
    pub write_timeout_s: f64,
    /// Keyframe points kept for a browser that joins late (12 bytes
    /// each as events: 2,000,000 is about 30 MB); past it, the oldest
    /// keyframes are thinned. The page thins its own past `page_points`.
    pub points_budget: usize,
    /// Points the page draws at most; past it, it thins its oldest keyframes.
    pub page_points: usize,
    /// Frames of the path kept for a late joiner (30 minutes at 30 Hz is
    /// 54,000); past it, its older half is thinned.
    pub path_budget: usize,
    /// Events queued for each viewer; one that falls this far behind is
    /// dropped and reconnects.
    pub queue: usize,
}

impl Default for ViewConfig {
    fn default() -> Self {
        let limits = HubLimits::default();
        Self {
            max_clients: 16,
            write_timeout_s: 5.0,
            points_budget: limits.points_budget,
            page_points: 1_500_000,
            path_budget: limits.path_budget,
            queue: limits.queue,
        }
    }
}

impl ViewConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=1024).contains(&self.max_clients) {
            return Err(format!(
                "view.max_clients = {} must be 1..=1024",
                self.max_clients
            ));
        }
        if !(self.write_timeout_s.is_finite() && (0.1..=600.0).contains(&self.write_timeout_s)) {
            return Err(format!(
                "view.write_timeout_s = {} must be 0.1..=600",
                self.write_timeout_s
            ));
        }
        for (name, v, min) in [
            ("points_budget", self.points_budget, 1000),
            ("page_points", self.page_points, 1000),
            ("path_budget", self.path_budget, 100),
            ("queue", self.queue, 16),
        ] {
            if v < min || v > 100_000_000 {
                return Err(format!("view.{name} = {v} must be {min}..=100000000"));
            }
        }
        Ok(())
    }

    pub fn limits(&self) -> HubLimits {
        HubLimits {
            points_budget: self.points_budget,
            path_budget: self.path_budget,
            queue: self.queue,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    #[error("the live view cannot listen on {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
    #[error("the live view's server: {0}")]
    Runtime(std::io::Error),
    #[error("{0}")]
    Address(String),
}

/// Parses a listen address: `HOST:PORT` with an IP address (`[::1]:8077`
/// for IPv6) or `localhost`.
pub fn parse_listen(text: &str) -> Result<SocketAddr, ViewError> {
    let text = text.trim();
    let fail = || {
        ViewError::Address(format!(
            "{text:?} is not an address to listen on: give IP:PORT (127.0.0.1:8077, [::1]:8077, 0.0.0.0:8077) or localhost:PORT"
        ))
    };
    if let Some(port) = text.strip_prefix("localhost:") {
        let port: u16 = port.parse().map_err(|_| fail())?;
        return Ok(SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), port));
    }
    text.parse().map_err(|_| fail())
}

/// Who may watch: anyone on this machine for a loopback address; with the
/// token for any other.
#[derive(Clone, Debug)]
pub struct Access {
    token: Option<String>,
}

impl Access {
    /// Open on loopback; a new random token (128 bits from the operating
    /// system's generator, through rand's thread generator) for any other address.
    pub fn for_address(addr: SocketAddr) -> Self {
        if addr.ip().is_loopback() {
            return Self { token: None };
        }
        use rand::Rng;
        let token: u128 = rand::rng().random();
        Self {
            token: Some(format!("{token:032x}")),
        }
    }

    /// Ok, or the status to refuse with: 401 without a token, 403 with a wrong one.
    pub fn check(&self, given: Option<&str>) -> Result<(), u16> {
        let Some(token) = &self.token else {
            return Ok(());
        };
        match given {
            None | Some("") => Err(401),
            Some(g) if constant_time_eq(g.as_bytes(), token.as_bytes()) => Ok(()),
            Some(_) => Err(403),
        }
    }

    /// The page's URL on `addr`.
    pub fn url(&self, addr: SocketAddr) -> String {
        match &self.token {
            None => format!("http://{addr}/"),
            Some(t) => format!("http://{addr}/?token={t}"),
        }
    }
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// A status sink that publishes a session's events to a hub.
pub struct ViewSink {
    pub hub: Arc<Hub>,
}

impl StatusSink for ViewSink {
    fn begin(&self, _: Option<usize>, _: bool) {}
    fn update(&self, _: &Status) {}
    fn finish(&self) {}
    fn watching(&self) -> bool {
        true
    }
    fn event(&self, event: &Event) {
        self.hub.publish(event);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn listen_addresses_parse_and_others_are_refused_with_the_forms_expected() {
        assert_eq!(parse_listen("127.0.0.1:8077").unwrap(), DEFAULT_ADDR);
        assert_eq!(parse_listen("localhost:8077").unwrap(), DEFAULT_ADDR);
        assert!(parse_listen("[::1]:9000").unwrap().ip().is_loopback());
        assert!(!parse_listen("0.0.0.0:9000").unwrap().ip().is_loopback());
        for bad in ["", "8077", "kitchen:8077", "127.0.0.1", "127.0.0.1:99999"] {
            let e = parse_listen(bad).unwrap_err().to_string();
            assert!(e.contains("IP:PORT"), "{e}");
        }
    }

    #[test]
    fn loopback_needs_no_token_and_any_other_address_refuses_a_missing_or_wrong_one() {
        let open = Access::for_address(DEFAULT_ADDR);
        assert_eq!(open.check(None), Ok(()));
        assert_eq!(open.url(DEFAULT_ADDR), "http://127.0.0.1:8077/");
        let any = "0.0.0.0:8077".parse().unwrap();
        let guarded = Access::for_address(any);
        let url = guarded.url(any);
        let token = url.split("token=").nth(1).unwrap();
        assert_eq!(token.len(), 32);
        assert_eq!(guarded.check(None), Err(401));
        assert_eq!(guarded.check(Some("")), Err(401));
        assert_eq!(guarded.check(Some("0123")), Err(403));
        assert_eq!(guarded.check(Some(token)), Ok(()));
        assert_ne!(
            Access::for_address(any).url(any),
            url,
            "a new token each time"
        );
    }
}
