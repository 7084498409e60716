//! The metrics endpoint: a deliberately small HTTP/1.1 server that answers `GET /metrics`
//! (and `HEAD`) with the text a render function returns, one request per connection.
//!
//! It runs on a thread with a single-threaded tokio runtime of its own, so that however
//! it is used (a flood of connections, clients that send slowly or never read) it cannot
//! take time from the gRPC service's runtime. And it is bounded: at most
//! [`ServeLimits::connections`] connections at once (further ones wait in the listen
//! backlog, as the gRPC port's do), a request head of at most
//! [`ServeLimits::request_bytes`] (431 beyond), read within
//! [`ServeLimits::read_timeout`] from the accept and written within
//! [`ServeLimits::write_timeout`]. Other paths get 404, other methods 405, anything
//! that is not an HTTP/1 request 400.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{oneshot, Semaphore};

use super::text::CONTENT_TYPE;
use crate::error::{CommonError, Result};

/// What one client may cost the endpoint.
#[derive(Debug, Clone, Copy)]
pub struct ServeLimits {
    /// Connections served at once.
    pub connections: usize,
    /// Bytes of a request head (request line and headers).
    pub request_bytes: usize,
    /// Time from the accept to the end of the request head.
    pub read_timeout: Duration,
    /// Time to write the answer.
    pub write_timeout: Duration,
}

impl Default for ServeLimits {
    fn default() -> Self {
        Self {
            connections: 8,
            request_bytes: 8 * 1024,
            read_timeout: Duration::from_secs(5),
            write_timeout: Duration::from_secs(5),
        }
    }
}

/// Renders the metrics text of one scrape.
pub type Render = Arc<dyn Fn() -> String + Send + Sync>;

/// The running endpoint; dropping it stops it (open connections are dropped too).
pub struct MetricsServer {
    addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl MetricsServer {
    /// Serves `render`'s text on `listener` (bound by the caller, so that a taken port is
    /// an error of the command that names it) until dropped.
    pub fn start(
        listener: std::net::TcpListener,
        render: Render,
        limits: ServeLimits,
    ) -> Result<Self> {
        let err = |e: std::io::Error| CommonError::Metrics(format!("the metrics endpoint: {e}"));
        let addr = listener.local_addr().map_err(err)?;
        listener.set_nonblocking(true).map_err(err)?;
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(err)?;
        let listener = {
            let _in_rt = rt.enter();
            TcpListener::from_std(listener).map_err(err)?
        };
        let (tx, rx) = oneshot::channel();
        let thread = std::thread::Builder::new()
            .name("metrics".into())
            .spawn(move || rt.block_on(accept_loop(listener, render, limits, rx)))
            .map_err(err)?;
        Ok(Self { addr, stop: Some(tx), thread: Some(thread) })
    }

    /// The address it serves on.
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }
}

impl Drop for MetricsServer {
    fn drop(&mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

async fn accept_loop(
    listener: TcpListener,
    render: Render,
    limits: ServeLimits,
    mut stop: oneshot::Receiver<()>,
) {
    let places = Arc::new(Semaphore::new(limits.connections.max(1)));
    loop {
        // A place first, then the accept: beyond the limit clients wait in the backlog.
        let permit = tokio::select! {
            p = places.clone().acquire_owned() => p.expect("the semaphore is never closed"),
            _ = &mut stop => return,
        };
        let sock = tokio::select! {
            r = listener.accept() => match r {
                Ok((sock, _)) => sock,
                Err(e) => {
                    // Out of file descriptors, say: wait rather than spin.
                    tracing::warn!(error = %e, "metrics endpoint: accept failed");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            },
            _ = &mut stop => return,
        };
        let render = render.clone();
        tokio::spawn(async move {
            let _permit = permit;
            serve_one(sock, &render, &limits).await;
        });
    }
}

/// What reading a request head gave.
enum Head {
    /// The bytes up to the blank line that ends the head.
    Complete(Vec<u8>),
    TooLarge,
    /// The client closed before sending a whole head.
    Closed,
}

async fn read_head(sock: &mut TcpStream, most: usize) -> std::io::Result<Head> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    loop {
        let n = sock.read(&mut chunk).await?;
        if n == 0 {
            return Ok(Head::Closed);
        }
        buf.extend_from_slice(&chunk[..n]);
        if let Some(end) = find(&buf, b"\r\n\r\n") {
            buf.truncate(end);
            return Ok(Head::Complete(buf));
        }
        if buf.len() >= most {
            return Ok(Head::TooLarge);
        }
    }
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

async fn serve_one(mut sock: TcpStream, render: &Render, l: &ServeLimits) {
    let answer =
        match tokio::time::timeout(l.read_timeout, read_head(&mut sock, l.request_bytes)).await {
            Err(_) => {
                tracing::debug!("metrics endpoint: no whole request in time");
                Some(plain(408, "Request Timeout", "no whole request in time\n"))
            }
            Ok(Err(_)) | Ok(Ok(Head::Closed)) => None,
            Ok(Ok(Head::TooLarge)) => Some(plain(
                431,
                "Request Header Fields Too Large",
                &format!("the request head is over {} bytes\n", l.request_bytes),
            )),
            Ok(Ok(Head::Complete(head))) => Some(route(&head, render)),
        };
    let Some(answer) = answer else { return };
    let write = async {
        sock.write_all(&answer).await?;
        sock.shutdown().await
    };
    if !matches!(tokio::time::timeout(l.write_timeout, write).await, Ok(Ok(()))) {
        return;
    }
    // Read a little of what the client may still be sending, so that closing does not
    // reset the connection before it has read the answer.
    let drain = async {
        let mut sink = [0u8; 4096];
        let mut left = 64 * 1024usize;
        while left > 0 {
            match sock.read(&mut sink).await {
                Ok(0) | Err(_) => break,
                Ok(n) => left = left.saturating_sub(n),
            }
        }
    };
    let _ = tokio::time::timeout(Duration::from_millis(500), drain).await;
}

/// The answer to a whole request head.
fn route(head: &[u8], render: &Render) -> Vec<u8> {
    let line = head.split(|b| *b == b'\n').next().unwrap_or_default();
    let line = String::from_utf8_lossy(line);
    let mut parts = line.trim_end_matches('\r').split(' ');
    let (Some(method), Some(target), Some(version), None) =
        (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        return plain(400, "Bad Request", "not an HTTP/1 request line\n");
    };
    if !version.starts_with("HTTP/1.") {
        return plain(400, "Bad Request", "only HTTP/1.0 and HTTP/1.1 are served\n");
    }
    let path = target.split('?').next().unwrap_or_default();
    if path != "/metrics" {
        return plain(404, "Not Found", "only /metrics is served here\n");
    }
    match method {
        "GET" | "HEAD" => {
            let body = render();
            let mut out = header(200, "OK", CONTENT_TYPE, body.len(), "");
            if method == "GET" {
                out.extend_from_slice(body.as_bytes());
            }
            out
        }
        _ => {
            let body = "only GET and HEAD are served\n";
            let mut out =
                header(405, "Method Not Allowed", "text/plain", body.len(), "Allow: GET, HEAD\r\n");
            out.extend_from_slice(body.as_bytes());
            out
        }
    }
}

fn header(code: u16, reason: &str, content_type: &str, len: usize, extra: &str) -> Vec<u8> {
    format!(
        "HTTP/1.1 {code} {reason}\r\nContent-Type: {content_type}\r\nContent-Length: {len}\r\n\
         {extra}Connection: close\r\n\r\n"
    )
    .into_bytes()
}

fn plain(code: u16, reason: &str, body: &str) -> Vec<u8> {
    let mut out = header(code, reason, "text/plain", body.len(), "");
    out.extend_from_slice(body.as_bytes());
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read, Write};
    use std::net::TcpStream as StdStream;

    fn ask(addr: SocketAddr, request: &[u8]) -> String {
        let mut s = StdStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        s.write_all(request).unwrap();
        let mut out = String::new();
        let _ = s.read_to_string(&mut out);
        out
    }

    fn server(limits: ServeLimits) -> MetricsServer {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        MetricsServer::start(l, Arc::new(|| "iqrl_up 1\n".to_string()), limits).unwrap()
    }

    #[test]
    fn serves_get_metrics_only() {
        let s = server(ServeLimits::default());
        let a = s.local_addr();
        let ok = ask(a, b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n");
        assert!(ok.starts_with("HTTP/1.1 200 OK\r\n"), "{ok}");
        assert!(ok.contains("Content-Type: text/plain; version=0.0.4"), "{ok}");
        assert!(ok.ends_with("\r\n\r\niqrl_up 1\n"), "{ok}");
        let head = ask(a, b"HEAD /metrics HTTP/1.0\r\n\r\n");
        assert!(head.starts_with("HTTP/1.1 200") && head.ends_with("\r\n\r\n"), "{head}");
        assert!(ask(a, b"GET / HTTP/1.1\r\n\r\n").starts_with("HTTP/1.1 404"));
        assert!(ask(a, b"GET /metricsx HTTP/1.1\r\n\r\n").starts_with("HTTP/1.1 404"));
        let post = ask(a, b"POST /metrics HTTP/1.1\r\nContent-Length: 2\r\n\r\nab");
        assert!(post.starts_with("HTTP/1.1 405") && post.contains("Allow: GET, HEAD"), "{post}");
        assert!(ask(a, b"hello\r\n\r\n").starts_with("HTTP/1.1 400"));
        assert!(ask(a, b"GET /metrics HTTP/2.0\r\n\r\n").starts_with("HTTP/1.1 400"));
    }

    #[test]
    fn oversized_and_slow_requests_are_cut_off() {
        let limits = ServeLimits {
            connections: 2,
            request_bytes: 512,
            read_timeout: Duration::from_millis(300),
            ..Default::default()
        };
        let s = server(limits);
        let a = s.local_addr();
        let mut big = b"GET /metrics HTTP/1.1\r\nX-Pad: ".to_vec();
        big.extend(std::iter::repeat_n(b'a', 4096));
        big.extend_from_slice(b"\r\n\r\n");
        assert!(ask(a, &big).starts_with("HTTP/1.1 431"));
        // Two clients that never finish take both places; a third waits until they are
        // cut off, then is served.
        let idle: Vec<StdStream> = (0..2).map(|_| StdStream::connect(a).unwrap()).collect();
        let ok = ask(a, b"GET /metrics HTTP/1.1\r\n\r\n");
        assert!(ok.starts_with("HTTP/1.1 200"), "{ok}");
        drop(idle);
    }
}
