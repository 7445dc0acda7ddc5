//! Headless Chromium through chromedriver (Debian's chromium and
//! chromium-driver, which .ci/run installs), for the tests that open a page:
//! the W3C WebDriver API over a minimal HTTP/1.1 client.

use std::io::{BufRead, Read, Write};
use std::path::Path;

/// chromedriver with one browser session; both stopped when dropped.
pub struct Browser {
    driver: std::process::Child,
    port: u16,
    id: String,
    _profile: tempfile::TempDir,
}

impl Browser {
    /// Starts chromedriver and a headless Chromium `width` × `height`,
    /// with software WebGL (SwiftShader) and no background network.
    pub fn start(width: u32, height: u32) -> Self {
        let (chromium, chromedriver) = ("/usr/bin/chromium", "/usr/bin/chromedriver");
        assert!(
            Path::new(chromium).is_file() && Path::new(chromedriver).is_file(),
            "this test needs Debian's chromium and chromium-driver: apt-get install chromium chromium-driver (as .ci/run does)"
        );
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let mut child = std::process::Command::new(chromedriver)
            .arg(format!("--port={port}"))
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("chromedriver starts");
        let out = child.stdout.take().unwrap();
        // chromedriver says when it listens.
        let mut lines = std::io::BufReader::new(out).lines();
        assert!(
            lines.any(|l| l.is_ok_and(|l| l.contains("started successfully"))),
            "chromedriver did not start"
        );
        let profile = tempfile::tempdir().unwrap();
        // The flags a closed network needs (background fetches off), a
        // container needs (no sandbox as root, no /dev/shm limits), and
        // WebGL without a GPU needs (SwiftShader).
        let args = [
            "--headless=new".to_owned(),
            "--no-sandbox".into(),
            "--disable-dev-shm-usage".into(),
            "--use-angle=swiftshader".into(),
            "--enable-unsafe-swiftshader".into(),
            "--disable-quic".into(),
            "--no-first-run".into(),
            "--disable-background-networking".into(),
            "--disable-component-update".into(),
            "--disable-sync".into(),
            format!("--window-size={width},{height}"),
            format!("--user-data-dir={}", profile.path().display()),
        ];
        let session = webdriver(
            port,
            "POST",
            "/session",
            Some(serde_json::json!({"capabilities": {"alwaysMatch": {
                "browserName": "chrome",
                "goog:chromeOptions": {"binary": chromium, "args": args},
                "goog:loggingPrefs": {"browser": "ALL"}
            }}})),
        );
        let id = session["sessionId"].as_str().unwrap().to_owned();
        Self {
            driver: child,
            port,
            id,
            _profile: profile,
        }
    }

    /// A WebDriver command of this session (`path` after `/session/ID`).
    pub fn command(
        &self,
        method: &str,
        path: &str,
        body: Option<serde_json::Value>,
    ) -> serde_json::Value {
        webdriver(
            self.port,
            method,
            &format!("/session/{}{path}", self.id),
            body,
        )
    }

    pub fn open(&self, url: &str) {
        self.command("POST", "/url", Some(serde_json::json!({ "url": url })));
    }

    /// Runs `script` (a function body) in the page and returns its value.
    pub fn eval(&self, script: &str) -> serde_json::Value {
        self.command(
            "POST",
            "/execute/sync",
            Some(serde_json::json!({"script": script, "args": []})),
        )
    }

    /// Runs `script`, which calls `arguments[arguments.length - 1]` with its value.
    pub fn eval_async(&self, script: &str) -> serde_json::Value {
        self.command(
            "POST",
            "/execute/async",
            Some(serde_json::json!({"script": script, "args": []})),
        )
    }

    /// The page as a PNG.
    pub fn screenshot(&self) -> Vec<u8> {
        use base64::Engine;
        let shot = self.command("GET", "/screenshot", None);
        base64::engine::general_purpose::STANDARD
            .decode(shot.as_str().unwrap())
            .unwrap()
    }

    pub fn resize(&self, width: u64, height: u64) {
        self.command(
            "POST",
            "/window/rect",
            Some(serde_json::json!({"width": width, "height": height})),
        );
    }

    /// The console's entries of level SEVERE so far.
    pub fn severe_console_entries(&self) -> Vec<serde_json::Value> {
        let log = self.command(
            "POST",
            "/se/log",
            Some(serde_json::json!({"type": "browser"})),
        );
        log.as_array()
            .unwrap()
            .iter()
            .filter(|e| e["level"] == "SEVERE")
            .cloned()
            .collect()
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = std::panic::catch_unwind(|| {
            webdriver(self.port, "DELETE", &format!("/session/{}", self.id), None)
        });
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

/// One WebDriver request, one connection, JSON in and out.
fn webdriver(
    port: u16,
    method: &str,
    path: &str,
    body: Option<serde_json::Value>,
) -> serde_json::Value {
    let body = body.map(|b| b.to_string()).unwrap_or_default();
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).expect("chromedriver listens");
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    // Headers, then the body by its Content-Length (chromedriver may keep
    // the connection open) or its chunks.
    let mut reader = std::io::BufReader::new(s);
    let mut head = String::new();
    loop {
        let mut line = String::new();
        if reader.read_line(&mut line).unwrap() == 0 || line == "\r\n" {
            break;
        }
        head.push_str(&line);
    }
    let lower = head.to_ascii_lowercase();
    let mut body = Vec::new();
    if let Some(len) = lower
        .lines()
        .find_map(|l| l.strip_prefix("content-length:"))
        .and_then(|v| v.trim().parse::<usize>().ok())
    {
        body.resize(len, 0);
        reader.read_exact(&mut body).unwrap();
    } else if lower.contains("transfer-encoding: chunked") {
        loop {
            let mut size = String::new();
            reader.read_line(&mut size).unwrap();
            let n = usize::from_str_radix(size.trim(), 16).unwrap_or(0);
            let mut chunk = vec![0; n + 2];
            reader.read_exact(&mut chunk).unwrap();
            if n == 0 {
                break;
            }
            body.extend_from_slice(&chunk[..n]);
        }
    } else {
        reader.read_to_end(&mut body).unwrap();
    }
    let payload = String::from_utf8_lossy(&body).into_owned();
    let v: serde_json::Value = serde_json::from_str(&payload)
        .unwrap_or_else(|e| panic!("{method} {path}: not JSON ({e}): {head}\n{payload}"));
    assert!(
        head.starts_with("HTTP/1.1 200"),
        "{method} {path}: {head}\n{v}"
    );
    v["value"].clone()
}
