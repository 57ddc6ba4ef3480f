//! The live viewer (`gats-serve --viewer ADDR`): a plain HTML + JS page served by the
//! server itself, listing its sessions and showing one live — real, dream and difference
//! frames, reward and error curves, resync and pause — from the session's events.
//!
//! A small HTTP/1.1 server on tokio: `GET /` (the page), `GET /api/sessions` (JSON),
//! `GET /api/events/<id>` (Server-Sent Events, one JSON object per session event),
//! `POST /api/env/<id>/resync`. Session ids are capabilities, so the viewer binds to
//! loopback unless told otherwise and the listing never goes over Zenoh. Bounded: at most
//! [`MAX_CONNECTIONS`] connections, request heads of at most [`MAX_HEAD_BYTES`], read
//! within [`HEAD_TIMEOUT`]; a viewer that falls behind loses events, never the session
//! its speed.

use super::events::Watchers;
use super::handler::Service;
use crate::sim::Simulator;
use gats_schemas::{EnvEvent, EventKind, ResyncRequest, StepReply};
use serde_json::{json, Value};
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

/// The page.
const INDEX: &str = include_str!("viewer.html");

/// Connections served at once; more wait for a place.
pub const MAX_CONNECTIONS: usize = 32;
/// Longest request head read.
pub const MAX_HEAD_BYTES: usize = 8 << 10;
/// How long a connection may take to send its request head.
pub const HEAD_TIMEOUT: Duration = Duration::from_secs(5);
/// Events queued per watching page before it loses the newest.
pub const EVENT_QUEUE: usize = 256;
/// A comment line keeps an idle event stream open through proxies this often.
const KEEPALIVE: Duration = Duration::from_secs(10);

/// Serves the viewer on `listener` until aborted.
pub async fn run<S: Simulator>(
    listener: TcpListener,
    service: Arc<Service<S>>,
    watchers: Arc<Watchers>,
) {
    let places = Arc::new(tokio::sync::Semaphore::new(MAX_CONNECTIONS));
    loop {
        let Ok(place) = places.clone().acquire_owned().await else {
            return;
        };
        let (stream, _) = match listener.accept().await {
            Ok(c) => c,
            Err(e) => {
                tracing::warn!("viewer: accept failed: {e}");
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        let (service, watchers) = (service.clone(), watchers.clone());
        tokio::spawn(async move {
            if let Err(e) = connection(stream, &service, &watchers).await {
                tracing::debug!("viewer connection: {e}");
            }
            drop(place);
        });
    }
}

/// A parsed request line.
#[derive(Debug, PartialEq, Eq)]
struct Request {
    method: String,
    path: String,
}

/// Reads the request head (up to the blank line) and parses its first line.
async fn read_head(stream: &mut TcpStream) -> std::io::Result<Option<Request>> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    while !buf.windows(4).any(|w| w == b"\r\n\r\n") {
        if buf.len() > MAX_HEAD_BYTES {
            return Ok(None);
        }
        let n = stream.read(&mut chunk).await?;
        if n == 0 {
            return Ok(None);
        }
        buf.extend_from_slice(&chunk[..n]);
    }
    Ok(parse_request_line(&buf))
}

fn parse_request_line(head: &[u8]) -> Option<Request> {
    let line = head.split(|&b| b == b'\r').next()?;
    let line = std::str::from_utf8(line).ok()?;
    let mut parts = line.split(' ');
    let (method, target) = (parts.next()?, parts.next()?);
    parts.next().filter(|v| v.starts_with("HTTP/1."))?;
    let path = target.split('?').next()?;
    Some(Request {
        method: method.to_string(),
        path: path.to_string(),
    })
}

async fn respond(
    stream: &mut TcpStream,
    status: &str,
    content_type: &str,
    body: &[u8],
) -> std::io::Result<()> {
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\n\
         Cache-Control: no-store\r\nConnection: close\r\n\r\n",
        body.len()
    );
    stream.write_all(head.as_bytes()).await?;
    stream.write_all(body).await?;
    stream.shutdown().await
}

async fn respond_json(stream: &mut TcpStream, status: &str, v: &Value) -> std::io::Result<()> {
    respond(stream, status, "application/json", v.to_string().as_bytes()).await
}

async fn connection<S: Simulator>(
    mut stream: TcpStream,
    service: &Arc<Service<S>>,
    watchers: &Watchers,
) -> std::io::Result<()> {
    let Ok(head) = tokio::time::timeout(HEAD_TIMEOUT, read_head(&mut stream)).await else {
        return Ok(());
    };
    let Some(req) = head? else {
        return respond(&mut stream, "400 Bad Request", "text/plain", b"bad request").await;
    };
    let parts: Vec<&str> = req.path.trim_matches('/').split('/').collect();
    match (req.method.as_str(), parts.as_slice()) {
        ("GET", [""]) | ("GET", ["index.html"]) => {
            respond(
                &mut stream,
                "200 OK",
                "text/html; charset=utf-8",
                INDEX.as_bytes(),
            )
            .await
        }
        ("GET", ["api", "sessions"]) => {
            let model = service.simulator().map(|s| s.describe().kind);
            let v = json!({
                "namespace": service.info().namespace,
                "model": model,
                "sessions": service.sessions().list(),
            });
            respond_json(&mut stream, "200 OK", &v).await
        }
        ("GET", ["api", "events", id]) => match id.parse::<u64>() {
            Ok(id) if service.sessions().get(id).is_some() => {
                stream_events(stream, watchers, id).await
            }
            _ => not_found(&mut stream).await,
        },
        ("POST", ["api", "env", id, "resync"]) => {
            let Ok(id) = id.parse::<u64>() else {
                return not_found(&mut stream).await;
            };
            let (service, key) = (service.clone(), service.keys().resync(id));
            let body = gats_schemas::encode(&ResyncRequest {}).unwrap_or_default();
            let answer = tokio::task::spawn_blocking(move || service.handle(&key, &body)).await;
            match answer {
                Ok(Ok(_)) => respond_json(&mut stream, "200 OK", &json!({"ok": true})).await,
                Ok(Err(e)) => {
                    let v = json!({"error": {"code": e.code.as_str(), "message": e.message}});
                    respond_json(&mut stream, "400 Bad Request", &v).await
                }
                Err(_) => {
                    let v = json!({"error": {"code": "internal", "message": "resync failed"}});
                    respond_json(&mut stream, "500 Internal Server Error", &v).await
                }
            }
        }
        _ => not_found(&mut stream).await,
    }
}

async fn not_found(stream: &mut TcpStream) -> std::io::Result<()> {
    respond(stream, "404 Not Found", "text/plain", b"not found").await
}

/// The session's events as Server-Sent Events until it closes or the page goes away.
async fn stream_events(
    mut stream: TcpStream,
    watchers: &Watchers,
    env_id: u64,
) -> std::io::Result<()> {
    let mut rx = watchers.watch(env_id, EVENT_QUEUE);
    stream
        .write_all(
            b"HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\nCache-Control: no-store\r\n\
              Connection: keep-alive\r\n\r\n: gats events\n\n",
        )
        .await?;
    loop {
        let event = match tokio::time::timeout(KEEPALIVE, rx.recv()).await {
            Ok(Some(e)) => e,
            Ok(None) => return Ok(()),
            Err(_) => {
                stream.write_all(b": keepalive\n\n").await?;
                continue;
            }
        };
        let line = format!("data: {}\n\n", page_event(&event));
        stream.write_all(line.as_bytes()).await?;
        if event.kind == EventKind::Close {
            return stream.shutdown().await;
        }
    }
}

/// The newest frame of an observation (`[.., h, w]` uint8) as base64, with its size.
fn newest_frame(obs: &gats_schemas::Observation) -> Option<(String, u32, u32)> {
    let [.., h, w] = obs.shape.as_slice() else {
        return None;
    };
    let n = (*h as usize).checked_mul(*w as usize)?;
    let start = obs.data.len().checked_sub(n)?;
    Some((base64(&obs.data[start..]), *w, *h))
}

/// What the page draws from one event: the newest real and dream frames (base64 grey
/// bytes), reward and episode return, and for paired sessions the errors.
fn page_event(e: &EnvEvent) -> Value {
    let mut v = json!({
        "seq": e.seq,
        "kind": e.kind,
        "env_kind": e.env_kind,
        "action": e.action,
    });
    let Some(r) = &e.result else {
        return v;
    };
    let StepReply {
        obs,
        reward,
        terminated,
        truncated,
        info,
    } = r;
    v["reward"] = json!(reward);
    v["terminated"] = json!(terminated);
    v["truncated"] = json!(truncated);
    v["episode_return"] = json!(info.episode_return);
    v["elapsed_steps"] = json!(info.elapsed_steps);
    if let Some((data, w, h)) = newest_frame(obs) {
        let side = if e.env_kind == gats_schemas::EnvKind::Dream {
            "dream"
        } else {
            "real"
        };
        v[side] = json!(data);
        v["width"] = json!(w);
        v["height"] = json!(h);
    }
    if let Some(p) = &info.paired {
        if let Some((data, _, _)) = newest_frame(&p.dream_obs) {
            v["dream"] = json!(data);
        }
        v["dream_reward"] = json!(p.dream_reward);
        v["l1"] = json!(p.l1);
        v["psnr"] = json!(p.psnr);
        v["steps_since_sync"] = json!(p.steps_since_sync);
        v["objects"] = json!(p.objects);
    }
    v
}

/// Standard base64 with padding.
fn base64(bytes: &[u8]) -> String {
    const ABC: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [
            chunk[0],
            *chunk.get(1).unwrap_or(&0),
            *chunk.get(2).unwrap_or(&0),
        ];
        let n = (b[0] as u32) << 16 | (b[1] as u32) << 8 | b[2] as u32;
        for i in 0..4 {
            if i <= chunk.len() {
                out.push(ABC[(n >> (18 - 6 * i) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use gats_schemas::{Dtype, EnvKind, Observation, PairedInfo, StepInfo};

    #[test]
    fn base64_is_the_standard_one() {
        assert_eq!(base64(b""), "");
        assert_eq!(base64(b"f"), "Zg==");
        assert_eq!(base64(b"fo"), "Zm8=");
        assert_eq!(base64(b"foo"), "Zm9v");
        assert_eq!(base64(b"foobar"), "Zm9vYmFy");
        assert_eq!(base64(&[0, 255, 128]), "AP+A");
    }

    #[test]
    fn request_lines_parse_and_junk_does_not() {
        let r = parse_request_line(b"GET /api/events/12?x=1 HTTP/1.1\r\nHost: a\r\n\r\n");
        assert_eq!(
            r,
            Some(Request {
                method: "GET".into(),
                path: "/api/events/12".into()
            })
        );
        assert_eq!(parse_request_line(b"GET /\r\n\r\n"), None);
        assert_eq!(parse_request_line(b"\xff\xfe / HTTP/1.1\r\n\r\n"), None);
        assert_eq!(parse_request_line(b"GET / SMTP\r\n\r\n"), None);
    }

    fn obs(fill: impl Fn(usize) -> u8) -> Observation {
        Observation {
            shape: vec![4, 2, 3],
            dtype: Dtype::Uint8,
            data: (0..24).map(fill).collect(),
        }
    }

    #[test]
    fn a_paired_event_gives_the_page_both_newest_frames_and_the_errors() {
        let info = StepInfo {
            episode_return: -2.0,
            paired: Some(PairedInfo {
                dream_obs: obs(|i| 100 + i as u8),
                dream_reward: 0.0,
                dream_terminated: false,
                reward_probs: [0.0, 1.0, 0.0],
                l1: 0.25,
                psnr: 31.0,
                reward_agree: true,
                steps_since_sync: 5,
                objects: None,
            }),
            ..StepInfo::default()
        };
        let e = EnvEvent {
            env_id: 1,
            seq: 7,
            kind: EventKind::Step,
            env_kind: EnvKind::Paired,
            action: Some(3),
            result: Some(StepReply {
                obs: obs(|i| i as u8),
                reward: -1.0,
                terminated: false,
                truncated: false,
                info,
            }),
            error: None,
        };
        let v = page_event(&e);
        // The newest frame is the last 2 × 3 bytes of the stack: 18..24.
        assert_eq!(v["real"], base64(&[18, 19, 20, 21, 22, 23]));
        assert_eq!(v["dream"], base64(&[118, 119, 120, 121, 122, 123]));
        assert_eq!(
            (v["width"].as_u64(), v["height"].as_u64()),
            (Some(3), Some(2))
        );
        assert_eq!(v["seq"], 7);
        assert_eq!(v["kind"], "step");
        assert_eq!(v["env_kind"], "paired");
        assert_eq!(v["reward"], -1.0);
        assert_eq!(v["steps_since_sync"], 5);
        assert_eq!(v["psnr"], 31.0);
        let close = EnvEvent {
            kind: EventKind::Close,
            result: None,
            ..e
        };
        assert_eq!(page_event(&close)["kind"], "close");
        assert!(page_event(&close).get("real").is_none());
    }
}
