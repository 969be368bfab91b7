//! A scripted OpenAI-compatible server on loopback, for the tests and the
//! throughput benchmark: `127.0.0.1:0`, one thread per connection, one
//! request per connection (`Connection: close`), plain http or, with
//! `start_tls`, https with the certificate the caller gives. A responder
//! decides each reply from the request's index and body; every request is
//! recorded with its `Authorization` header, arrival time and when its
//! answer was written; a `GET` (`/v1/models`) is answered from
//! `set_models` (404 until set) and neither counted nor recorded.
//! `start_serial` serves one request at a time in
//! arrival order, as llama.cpp's Python server does: the others wait,
//! already received.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::{Value, json};

/// What the stub answers.
#[derive(Clone, Debug)]
pub enum Reply {
    /// 200, an assistant message with one `tool_calls` entry.
    ToolCall { content: String, name: String, arguments: Value },
    /// 200, an assistant message with text content only.
    Text(String),
    /// 200 with this body as is.
    Raw(String),
    /// This status with this body.
    Status(u16, String),
    /// 429 with a `Retry-After` of this many seconds.
    TooMany(u64),
    /// Waits, then answers.
    Delay(Duration, Box<Reply>),
}

/// One request the stub received.
#[derive(Clone, Debug)]
pub struct Received {
    pub body: Value,
    pub authorization: Option<String>,
    /// When its body had been read.
    pub at: Instant,
    /// When its answer had been written (or the client had gone).
    pub done: Option<Instant>,
}

/// The serial stub's turn: the next arrival number served.
#[derive(Default)]
struct Turns {
    next: Mutex<(u64, u64)>,
    turn: std::sync::Condvar,
}

type Responder = dyn Fn(usize, &Value) -> Reply + Send + Sync;

pub struct Stub {
    port: u16,
    tls: bool,
    stop: Arc<AtomicBool>,
    received: Arc<Mutex<Vec<Received>>>,
    models: Arc<Mutex<Option<String>>>,
    accept: Option<std::thread::JoinHandle<()>>,
}

/// A chat-completions body with `message` and token counts.
pub fn completion(message: Value) -> String {
    json!({
        "id": "stub",
        "object": "chat.completion",
        "choices": [{ "index": 0, "message": message, "finish_reason": "stop" }],
        "usage": { "prompt_tokens": 11, "completion_tokens": 7, "total_tokens": 18 },
    })
    .to_string()
}

fn render(reply: &Reply) -> (u16, String, Option<u64>) {
    match reply {
        Reply::ToolCall { content, name, arguments } => (
            200,
            completion(json!({
                "role": "assistant",
                "content": content,
                "tool_calls": [{ "id": "call_0", "type": "function",
                    "function": { "name": name, "arguments": arguments.to_string() } }],
            })),
            None,
        ),
        Reply::Text(t) => (200, completion(json!({ "role": "assistant", "content": t })), None),
        Reply::Raw(b) => (200, b.clone(), None),
        Reply::Status(s, b) => (*s, b.clone(), None),
        Reply::TooMany(s) => (429, "{\"error\":\"rate limited\"}".into(), Some(*s)),
        Reply::Delay(_, r) => render(r),
    }
}

fn serve<S: Read + Write>(
    stream: S,
    count: &AtomicUsize,
    responder: &Responder,
    received: &Mutex<Vec<Received>>,
    serial: Option<&Turns>,
    models: &Mutex<Option<String>>,
) -> Option<S> {
    let mut reader = BufReader::new(stream);
    let mut len = 0usize;
    let mut auth = None;
    let mut request_line = String::new();
    if reader.read_line(&mut request_line).unwrap_or(0) == 0 {
        return None;
    }
    let get = request_line.starts_with("GET ");
    loop {
        let mut line = String::new();
        if reader.read_line(&mut line).unwrap_or(0) == 0 {
            return None;
        }
        let l = line.trim_end();
        if l.is_empty() {
            break;
        }
        if let Some((k, v)) = l.split_once(':') {
            match k.trim().to_ascii_lowercase().as_str() {
                "content-length" => len = v.trim().parse().unwrap_or(0),
                "authorization" => auth = Some(v.trim().to_string()),
                _ => {}
            }
        }
    }
    if get {
        // `/v1/models`: not a request the responder sees or `received` counts.
        let reply = match models.lock().expect("lock").clone() {
            Some(b) => Reply::Raw(b),
            None => Reply::Status(404, "{\"error\":\"not found\"}".into()),
        };
        return write_reply(reader, &reply);
    }
    let mut body = vec![0u8; len];
    if reader.read_exact(&mut body).is_err() {
        return None;
    }
    let n = count.fetch_add(1, Ordering::SeqCst);
    let body: Value = serde_json::from_slice(&body).unwrap_or(Value::Null);
    let at = Instant::now();
    // Serial: a ticket in arrival order, served when its turn comes.
    let ticket = serial.map(|t| {
        let mut g = t.next.lock().expect("lock");
        g.1 += 1;
        g.1 - 1
    });
    if let (Some(t), Some(me)) = (serial, ticket) {
        let mut g = t.next.lock().expect("lock");
        while g.0 != me {
            g = t.turn.wait(g).expect("lock");
        }
    }
    let reply = responder(n, &body);
    let slot = {
        let mut r = received.lock().expect("lock");
        r.push(Received { body, authorization: auth, at, done: None });
        r.len() - 1
    };
    let written = write_reply(reader, &reply);
    received.lock().expect("lock")[slot].done = Some(Instant::now());
    if let Some(t) = serial {
        t.next.lock().expect("lock").0 += 1;
        t.turn.notify_all();
    }
    written
}

fn write_reply<S: Read + Write>(reader: BufReader<S>, reply: &Reply) -> Option<S> {
    let mut r = reply;
    while let Reply::Delay(d, inner) = r {
        std::thread::sleep(*d);
        r = inner;
    }
    let (status, text, retry_after) = render(r);
    let extra = retry_after.map(|s| format!("Retry-After: {s}\r\n")).unwrap_or_default();
    let head = format!(
        "HTTP/1.1 {status} Stub\r\nContent-Type: application/json\r\nContent-Length: {}\r\n{extra}Connection: close\r\n\r\n",
        text.len()
    );
    // One write, so no small-segment stall; the client may have given up (a
    // timeout): a broken pipe is fine.
    let mut stream = reader.into_inner();
    let _ = stream.write_all(format!("{head}{text}").as_bytes());
    let _ = stream.flush();
    Some(stream)
}

impl Stub {
    /// Starts a stub whose `responder(index, body)` picks each reply;
    /// `index` counts requests in arrival order from 0.
    pub fn start(responder: impl Fn(usize, &Value) -> Reply + Send + Sync + 'static) -> Stub {
        Stub::start_with(0, None, false, responder)
    }

    /// A stub that serves one request at a time, in arrival order.
    pub fn start_serial(responder: impl Fn(usize, &Value) -> Reply + Send + Sync + 'static) -> Stub {
        Stub::start_with(0, None, true, responder)
    }

    /// A stub on port `port` of loopback: a server restarted where it was.
    pub fn start_on(port: u16, responder: impl Fn(usize, &Value) -> Reply + Send + Sync + 'static) -> Stub {
        Stub::start_with(port, None, false, responder)
    }

    pub fn port(&self) -> u16 {
        self.port
    }

    /// An https stub presenting `tls`'s certificate.
    pub fn start_tls(
        tls: Arc<rustls::ServerConfig>,
        responder: impl Fn(usize, &Value) -> Reply + Send + Sync + 'static,
    ) -> Stub {
        Stub::start_with(0, Some(tls), false, responder)
    }

    fn start_with(
        port: u16,
        tls: Option<Arc<rustls::ServerConfig>>,
        serial: bool,
        responder: impl Fn(usize, &Value) -> Reply + Send + Sync + 'static,
    ) -> Stub {
        let turns = serial.then(|| Arc::new(Turns::default()));
        let listener = TcpListener::bind(("127.0.0.1", port)).expect("bind loopback");
        let port = listener.local_addr().expect("addr").port();
        let stop = Arc::new(AtomicBool::new(false));
        let received = Arc::new(Mutex::new(Vec::new()));
        let responder: Arc<Responder> = Arc::new(responder);
        let count = Arc::new(AtomicUsize::new(0));
        let models: Arc<Mutex<Option<String>>> = Arc::default();
        let (s, r, m) = (stop.clone(), received.clone(), models.clone());
        let is_tls = tls.is_some();
        let accept = std::thread::spawn(move || {
            for stream in listener.incoming() {
                if s.load(Ordering::SeqCst) {
                    break;
                }
                let Ok(stream) = stream else { continue };
                let (responder, r, count, tls) = (responder.clone(), r.clone(), count.clone(), tls.clone());
                let (turns, m) = (turns.clone(), m.clone());
                std::thread::spawn(move || {
                    let _ = stream.set_nodelay(true);
                    match tls {
                        None => {
                            serve(stream, &count, responder.as_ref(), &r, turns.as_deref(), &m);
                        }
                        Some(cfg) => {
                            let Ok(conn) = rustls::ServerConnection::new(cfg) else { return };
                            // A client that refuses the certificate ends the
                            // handshake: `serve` then reads nothing.
                            if let Some(mut s) =
                                serve(rustls::StreamOwned::new(conn, stream), &count, responder.as_ref(), &r, None, &m)
                            {
                                s.conn.send_close_notify();
                                let _ = s.flush();
                            }
                        }
                    }
                });
            }
        });
        Stub { port, tls: is_tls, stop, received, models, accept: Some(accept) }
    }

    /// What `GET .../models` answers from now on (200 with this body; 404
    /// until set).
    pub fn set_models(&self, body: String) {
        *self.models.lock().expect("lock") = Some(body);
    }

    /// The base URL to put in `openai:<base-url>#<model>`.
    pub fn base_url(&self) -> String {
        format!("{}://127.0.0.1:{}/v1", if self.tls { "https" } else { "http" }, self.port)
    }

    /// The requests received so far, in the order they were answered.
    pub fn received(&self) -> Vec<Received> {
        self.received.lock().expect("lock").clone()
    }
}

impl Drop for Stub {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        // Wake the accept loop.
        let _ = TcpStream::connect(("127.0.0.1", self.port));
        if let Some(h) = self.accept.take() {
            let _ = h.join();
        }
    }
}
