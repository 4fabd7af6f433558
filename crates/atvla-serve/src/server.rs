//! The websocket server: openpi's wire protocol (`openpi: src/openpi/serving/websocket_policy_server.py`,
//! client `packages/openpi-client/src/openpi_client/websocket_client_policy.py`) with limits.
//!
//! One port serves `GET /healthz` (200 `OK\n`) and a websocket on every other path. Per connection:
//! the metadata message first, then strictly one reply per request. Errors follow openpi (a text frame
//! with the message, then close 1011), but only the offending connection is closed: the server keeps
//! serving and new connections work.
//!
//! Inference never runs on the socket task. Decoding and inference run on tokio's blocking pool while
//! the connection task keeps reading the socket, so websocket pings are answered during a long
//! inference (tungstenite only writes queued pongs when the socket is read, written or flushed; the
//! Python `websockets` client closes the connection when a pong is 20 s late).

use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::Bytes;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::{ConnectInfo, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use rmpv::Value;
use serde_json::Map;
use tokio::net::TcpListener;
use tokio::sync::Semaphore;
use tracing::{debug, info, warn, Instrument};

use crate::adapter::{ActionDtype, Actions, Adapter, RequestError};
use crate::msgpack_numpy::{self, json_to_value, ndarray_value, NdArray};
use crate::policy::{Policy, PolicyError};

/// Close code openpi uses for every error (INTERNAL_ERROR).
pub const CLOSE_INTERNAL_ERROR: u16 = 1011;

/// Reply keys owned by the protocol; diagnostics may not overwrite them.
pub const RESERVED_REPLY_KEYS: &[&str] = &["actions", "server_timing", "policy_timing"];

/// Server settings. `Default` gives openpi's port on loopback with conservative limits.
#[derive(Debug, Clone, PartialEq)]
pub struct ServerConfig {
    /// Address to bind (openpi binds `0.0.0.0`; we default to loopback and let deployments opt in).
    pub host: String,
    /// Port (openpi default 8000; 0 picks a free one, see [`Server::local_addr`]).
    pub port: u16,
    /// Largest accepted websocket message (and frame). A LIBERO request is ~301 KB; four raw 480×640
    /// ALOHA cameras are ~3.7 MB.
    pub max_message_bytes: usize,
    /// Inferences running at once across all connections (a semaphore). One model on one device gains
    /// nothing from more, and each extra one costs activation memory.
    pub max_concurrent_inferences: usize,
    /// Open websocket connections accepted at once; more get HTTP 503 at the upgrade.
    pub max_connections: usize,
    /// Limit for one request from receipt to reply (queueing included). On expiry the client gets an
    /// error and the connection closes; the inference itself cannot be interrupted and finishes in the
    /// background, still holding its concurrency slot. `None`: no limit.
    pub request_timeout: Option<Duration>,
    /// When set, websocket upgrades need `Authorization: Api-Key <key>` (else HTTP 401). `/healthz` stays open.
    pub api_key: Option<String>,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            host: "127.0.0.1".into(),
            port: 8000,
            max_message_bytes: 16 << 20,
            max_concurrent_inferences: 1,
            max_connections: 64,
            request_timeout: Some(Duration::from_secs(600)),
            api_key: None,
        }
    }
}

/// Errors that stop the server.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The address could not be bound.
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        /// `host:port`.
        addr: String,
        /// Cause.
        source: std::io::Error,
    },
    /// The accept loop failed.
    #[error("server I/O error: {0}")]
    Io(#[from] std::io::Error),
    /// The configuration is unusable.
    #[error("invalid server configuration: {0}")]
    Config(String),
}

struct Shared {
    config: ServerConfig,
    policy: Arc<dyn Policy>,
    adapter: Adapter,
    metadata: Bytes,
    infer_slots: Arc<Semaphore>,
    decode_slots: Arc<Semaphore>,
    next_conn: AtomicU64,
    open_conns: Arc<AtomicUsize>,
}

/// A bound server, ready to run. Binding first lets callers learn the port (tests bind port 0).
pub struct Server {
    listener: TcpListener,
    app: Router,
    local_addr: SocketAddr,
}

impl Server {
    /// Binds `config.host:config.port` and prepares the routes. The policy's metadata is read here, once.
    pub async fn bind(
        config: ServerConfig,
        policy: Arc<dyn Policy>,
        adapter: Adapter,
    ) -> Result<Self, ServeError> {
        if config.max_concurrent_inferences == 0
            || config.max_connections == 0
            || config.max_message_bytes == 0
        {
            return Err(ServeError::Config("limits must be positive".into()));
        }
        let metadata = build_metadata(policy.as_ref(), &adapter)?;
        let addr = format!("{}:{}", config.host, config.port);
        let listener = TcpListener::bind(&addr)
            .await
            .map_err(|source| ServeError::Bind {
                addr: addr.clone(),
                source,
            })?;
        let local_addr = listener.local_addr()?;
        if !adapter.embodiment().has_norm_stats() {
            warn!(embodiment = %adapter.embodiment().name(), "no normalisation stats: state and actions pass through unnormalised");
        }
        info!(
            %local_addr,
            embodiment = %adapter.embodiment().name(),
            max_concurrent_inferences = config.max_concurrent_inferences,
            max_message_bytes = config.max_message_bytes,
            auth = config.api_key.is_some(),
            "atvla-serve listening"
        );
        let shared = Arc::new(Shared {
            infer_slots: Arc::new(Semaphore::new(config.max_concurrent_inferences)),
            // Decoding a maximal message can expand it ~40× in memory (msgpack nil arrays); bounding the
            // decodes in flight bounds that, independently of the connection count.
            decode_slots: Arc::new(Semaphore::new(2)),
            config,
            policy,
            adapter,
            metadata: Bytes::from(metadata),
            next_conn: AtomicU64::new(1),
            open_conns: Arc::new(AtomicUsize::new(0)),
        });
        let app = Router::new()
            .route("/healthz", get(healthz))
            .fallback(ws_entry)
            .with_state(shared);
        Ok(Server {
            listener,
            app,
            local_addr,
        })
    }

    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// Serves until the process ends.
    pub async fn run(self) -> Result<(), ServeError> {
        self.run_with_shutdown(std::future::pending()).await
    }

    /// Serves until `shutdown` resolves; then stops accepting and waits for open connections to end.
    pub async fn run_with_shutdown(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), ServeError> {
        axum::serve(
            self.listener,
            self.app.into_make_service_with_connect_info::<SocketAddr>(),
        )
        .with_graceful_shutdown(shutdown)
        .await?;
        Ok(())
    }
}

/// Binds and serves forever: `serve(ServerConfig::default(), Arc::new(policy), Adapter::preset("libero")?)`.
pub async fn serve(
    config: ServerConfig,
    policy: Arc<dyn Policy>,
    adapter: Adapter,
) -> Result<(), ServeError> {
    Server::bind(config, policy, adapter).await?.run().await
}

fn build_metadata(policy: &dyn Policy, adapter: &Adapter) -> Result<Vec<u8>, ServeError> {
    let mut meta = match policy.metadata() {
        serde_json::Value::Object(m) => m,
        serde_json::Value::Null => Map::new(),
        other => {
            return Err(ServeError::Config(format!(
                "policy metadata must be a JSON object, got {other}"
            )))
        }
    };
    meta.extend(adapter.metadata());
    Ok(msgpack_numpy::pack(&json_to_value(
        &serde_json::Value::Object(meta),
    )))
}

async fn healthz() -> &'static str {
    "OK\n"
}

fn api_key_ok(expected: &str, headers: &HeaderMap) -> bool {
    let Some(got) = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
    else {
        return false;
    };
    let Some(got) = got.strip_prefix("Api-Key ") else {
        return false;
    };
    // Compare without an early exit so the time taken does not reveal the matching prefix.
    got.len() == expected.len()
        && got
            .bytes()
            .zip(expected.bytes())
            .fold(0u8, |acc, (a, b)| acc | (a ^ b))
            == 0
}

async fn ws_entry(
    State(shared): State<Arc<Shared>>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
    headers: HeaderMap,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Response {
    if let Some(key) = &shared.config.api_key {
        if !api_key_ok(key, &headers) {
            warn!(%peer, "rejected connection: missing or wrong API key");
            return (
                StatusCode::UNAUTHORIZED,
                "missing or wrong 'Authorization: Api-Key <key>'\n",
            )
                .into_response();
        }
    }
    let ws = match ws {
        Ok(ws) => ws,
        Err(rejection) => return rejection.into_response(),
    };
    if shared.open_conns.load(Ordering::Relaxed) >= shared.config.max_connections {
        warn!(%peer, max = shared.config.max_connections, "rejected connection: too many open connections");
        return (
            StatusCode::SERVICE_UNAVAILABLE,
            "too many open connections\n",
        )
            .into_response();
    }
    let conn = shared.next_conn.fetch_add(1, Ordering::Relaxed);
    let max = shared.config.max_message_bytes;
    ws.max_message_size(max)
        .max_frame_size(max)
        .on_upgrade(move |socket| {
            let span = tracing::info_span!("conn", id = conn, %peer);
            handle_connection(socket, shared).instrument(span)
        })
}

/// Decrements the open-connection count however the handler ends.
struct ConnGuard(Arc<AtomicUsize>);

impl Drop for ConnGuard {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

/// Why a request got no actions.
#[derive(Debug)]
enum Failure {
    Request(RequestError),
    Policy(PolicyError),
    Panic(String),
    Timeout(Duration),
    Protocol(String),
}

impl Failure {
    fn outcome(&self) -> &'static str {
        match self {
            Failure::Request(_) | Failure::Policy(PolicyError::InvalidInput(_)) => {
                "invalid_request"
            }
            Failure::Policy(_) => "policy_error",
            Failure::Panic(_) => "policy_panic",
            Failure::Timeout(_) => "timeout",
            Failure::Protocol(_) => "protocol_error",
        }
    }

    fn message(&self) -> String {
        match self {
            Failure::Request(e) => format!("invalid request: {e}"),
            Failure::Policy(e @ PolicyError::InvalidInput(_)) => format!("invalid request: {e}"),
            Failure::Policy(e) => e.to_string(),
            Failure::Panic(msg) => format!("internal error: the policy panicked: {msg}"),
            Failure::Timeout(t) => format!("request timed out after {:.1} s", t.as_secs_f64()),
            Failure::Protocol(msg) => format!("protocol error: {msg}"),
        }
    }
}

fn join_failure(e: tokio::task::JoinError) -> Failure {
    match e.try_into_panic() {
        Ok(payload) => Failure::Panic(
            payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "non-string panic payload".into()),
        ),
        Err(e) => Failure::Panic(format!("task failed: {e}")),
    }
}

struct JobOk {
    actions: Actions,
    diagnostics: Map<String, serde_json::Value>,
    decode_ms: f64,
    queue_ms: f64,
    infer_ms: f64,
    policy_ms: f64,
}

type Job = Pin<Box<dyn Future<Output = Result<JobOk, Failure>> + Send>>;

struct InFlight {
    job: Job,
    request: u64,
    bytes: usize,
    received: Instant,
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1000.0
}

async fn run_job(shared: Arc<Shared>, data: Bytes) -> Result<JobOk, Failure> {
    let work = async {
        let t0 = Instant::now();
        let permit = shared
            .decode_slots
            .clone()
            .acquire_owned()
            .await
            .expect("semaphore is never closed");
        let s = shared.clone();
        // A 16 MiB message takes milliseconds to decode: too long to hold a runtime worker.
        let prepared = tokio::task::spawn_blocking(move || {
            let _permit = permit;
            // Image sizes are checked on the headers first: a too-large image is refused by name
            // before the decoder copies its pixels.
            s.adapter.check_frame(&data)?;
            let obs = msgpack_numpy::decode_map(&data)?;
            s.adapter.prepare(&obs)
        })
        .await
        .map_err(join_failure)?
        .map_err(Failure::Request)?;
        let decode_ms = ms(t0.elapsed());

        let t1 = Instant::now();
        let permit = shared
            .infer_slots
            .clone()
            .acquire_owned()
            .await
            .expect("semaphore is never closed");
        let queue_ms = ms(t1.elapsed());
        let s = shared.clone();
        // The permit moves into the blocking closure: if the client goes away or the request times out,
        // the slot stays taken until the inference really ends, so the concurrency limit holds.
        let (actions, diagnostics, policy_ms, infer_ms) = tokio::task::spawn_blocking(move || {
            let _permit = permit;
            let t = Instant::now();
            let out = s.policy.infer(prepared.input).map_err(Failure::Policy)?;
            let policy_ms = ms(t.elapsed());
            let actions = s
                .adapter
                .finish(&out, &prepared.state)
                .map_err(Failure::Policy)?;
            Ok::<_, Failure>((actions, out.diagnostics, policy_ms, ms(t.elapsed())))
        })
        .await
        .map_err(join_failure)??;
        Ok(JobOk {
            actions,
            diagnostics,
            decode_ms,
            queue_ms,
            infer_ms,
            policy_ms,
        })
    };
    match shared.config.request_timeout {
        Some(limit) => tokio::time::timeout(limit, work)
            .await
            .map_err(|_| Failure::Timeout(limit))?,
        None => work.await,
    }
}

fn reply_bytes(ok: JobOk, prev_total_ms: Option<f64>, dtype: ActionDtype) -> Vec<u8> {
    let shape = vec![ok.actions.horizon, ok.actions.dim];
    let arr = match dtype {
        ActionDtype::F32 => {
            NdArray::from_f32(shape, ok.actions.data.iter().map(|&x| x as f32).collect())
        }
        ActionDtype::F64 => NdArray::from_f64(shape, ok.actions.data),
    }
    .expect("adapter returns horizon × dim values");
    let mut timing = vec![
        (Value::from("infer_ms"), Value::F64(ok.infer_ms)),
        (Value::from("decode_ms"), Value::F64(ok.decode_ms)),
        (Value::from("queue_ms"), Value::F64(ok.queue_ms)),
    ];
    if let Some(p) = prev_total_ms {
        timing.insert(1, (Value::from("prev_total_ms"), Value::F64(p)));
    }
    // Key order as openpi: the policy's outputs, then policy_timing, then server_timing.
    let mut reply = vec![
        (Value::from("actions"), ndarray_value(&arr)),
        (
            Value::from("policy_timing"),
            Value::Map(vec![(Value::from("infer_ms"), Value::F64(ok.policy_ms))]),
        ),
        (Value::from("server_timing"), Value::Map(timing)),
    ];
    for (k, v) in ok.diagnostics {
        if RESERVED_REPLY_KEYS.contains(&k.as_str()) {
            warn!(key = %k, "policy diagnostic collides with a protocol key; dropped");
            continue;
        }
        reply.push((Value::from(k), json_to_value(&v)));
    }
    msgpack_numpy::pack(&Value::Map(reply))
}

async fn send_error(socket: &mut WebSocket, failure: &Failure) {
    let reason = match failure {
        Failure::Request(_)
        | Failure::Protocol(_)
        | Failure::Policy(PolicyError::InvalidInput(_)) => {
            "Invalid request. Error message included in previous frame."
        }
        _ => "Internal server error. Error message included in previous frame.",
    };
    // Errors are text frames: openpi clients treat any str message as an error.
    let _ = socket.send(Message::Text(failure.message().into())).await;
    let _ = socket
        .send(Message::Close(Some(CloseFrame {
            code: CLOSE_INTERNAL_ERROR,
            reason: reason.into(),
        })))
        .await;
    // Wait briefly for the client's close so the text frame is not lost to a TCP reset on unread data.
    let _ = tokio::time::timeout(Duration::from_secs(2), async {
        while let Some(Ok(_)) = socket.recv().await {}
    })
    .await;
}

/// True when the websocket layer refused a message for its size (tungstenite's
/// `Error::Capacity`: a frame or message over `max_message_bytes`).
fn is_capacity_error(e: axum::Error) -> bool {
    matches!(
        e.into_inner().downcast_ref::<tungstenite::Error>(),
        Some(tungstenite::Error::Capacity(_))
    )
}

async fn handle_connection(mut socket: WebSocket, shared: Arc<Shared>) {
    shared.open_conns.fetch_add(1, Ordering::Relaxed);
    let _guard = ConnGuard(shared.open_conns.clone());
    info!("connection opened");
    if let Err(e) = socket.send(Message::Binary(shared.metadata.clone())).await {
        info!(error = %e, "connection closed before the metadata was sent");
        return;
    }
    let mut requests = 0u64;
    let mut prev_total_ms: Option<f64> = None;
    let mut inflight: Option<InFlight> = None;
    loop {
        tokio::select! {
            msg = socket.recv() => {
                let msg = match msg {
                    None => {
                        if let Some(f) = &inflight {
                            info!(request = f.request, outcome = "client_gone", "connection closed during inference");
                        } else {
                            info!("connection closed");
                        }
                        return;
                    }
                    Some(Err(e)) => {
                        let text = e.to_string();
                        if is_capacity_error(e) {
                            let f = Failure::Protocol(format!(
                                "message larger than the server's limit of {} bytes ({text})",
                                shared.config.max_message_bytes
                            ));
                            warn!(request = requests + 1, outcome = f.outcome(), error = %text, "request refused");
                            send_error(&mut socket, &f).await;
                        } else {
                            info!(error = %text, "connection ended with a websocket error");
                        }
                        return;
                    }
                    Some(Ok(m)) => m,
                };
                match msg {
                    Message::Binary(data) => {
                        requests += 1;
                        if inflight.is_some() {
                            let f = Failure::Protocol("a request arrived before the previous reply (one request in flight per connection)".into());
                            warn!(request = requests, outcome = f.outcome(), "request refused");
                            send_error(&mut socket, &f).await;
                            return;
                        }
                        debug!(request = requests, bytes = data.len(), "request received");
                        inflight = Some(InFlight {
                            bytes: data.len(),
                            job: Box::pin(run_job(shared.clone(), data)),
                            request: requests,
                            received: Instant::now(),
                        });
                    }
                    Message::Text(_) => {
                        requests += 1;
                        let f = Failure::Protocol("text frames are not accepted; send msgpack-numpy in a binary frame".into());
                        warn!(request = requests, outcome = f.outcome(), "request refused");
                        send_error(&mut socket, &f).await;
                        return;
                    }
                    // tungstenite queues the pong itself; it is written on the next read, i.e. this loop.
                    Message::Ping(_) | Message::Pong(_) => {}
                    Message::Close(frame) => {
                        info!(code = frame.as_ref().map(|f| f.code), "client closed the connection");
                        return;
                    }
                }
            }
            result = async { (&mut inflight.as_mut().expect("guarded by the branch condition").job).await }, if inflight.is_some() => {
                let f = inflight.take().expect("guarded by the branch condition");
                match result {
                    Ok(ok) => {
                        let (decode_ms, queue_ms, infer_ms, policy_ms) = (ok.decode_ms, ok.queue_ms, ok.infer_ms, ok.policy_ms);
                        let bytes = reply_bytes(ok, prev_total_ms, shared.adapter.embodiment().spec().action_dtype);
                        let reply_len = bytes.len();
                        if let Err(e) = socket.send(Message::Binary(bytes.into())).await {
                            info!(request = f.request, outcome = "client_gone", error = %e, "reply could not be sent");
                            return;
                        }
                        let total_ms = ms(f.received.elapsed());
                        prev_total_ms = Some(total_ms);
                        info!(
                            request = f.request,
                            bytes = f.bytes,
                            reply_bytes = reply_len,
                            decode_ms,
                            queue_ms,
                            infer_ms,
                            policy_ms,
                            total_ms,
                            outcome = "ok",
                            "request served"
                        );
                    }
                    Err(failure) => {
                        warn!(
                            request = f.request,
                            bytes = f.bytes,
                            total_ms = ms(f.received.elapsed()),
                            outcome = failure.outcome(),
                            error = %failure.message(),
                            "request failed"
                        );
                        send_error(&mut socket, &failure).await;
                        return;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn api_key_check() {
        let mut h = HeaderMap::new();
        assert!(!api_key_ok("k1", &h));
        h.insert(header::AUTHORIZATION, "Api-Key k1".parse().unwrap());
        assert!(api_key_ok("k1", &h));
        assert!(!api_key_ok("k2", &h));
        assert!(!api_key_ok("k1x", &h));
        h.insert(header::AUTHORIZATION, "Bearer k1".parse().unwrap());
        assert!(!api_key_ok("k1", &h));
    }

    #[test]
    fn reserved_diagnostics_are_dropped() {
        let mut diagnostics = Map::new();
        diagnostics.insert("actions".into(), serde_json::json!(1));
        diagnostics.insert("uncertainty".into(), serde_json::json!(0.25));
        let ok = JobOk {
            actions: Actions {
                horizon: 1,
                dim: 2,
                data: vec![1.0, 2.0],
            },
            diagnostics,
            decode_ms: 0.0,
            queue_ms: 0.0,
            infer_ms: 1.0,
            policy_ms: 1.0,
        };
        let d = msgpack_numpy::decode_map(&reply_bytes(ok, Some(3.0), ActionDtype::F32)).unwrap();
        assert!(matches!(
            d.get("actions"),
            Some(msgpack_numpy::Item::Array(_))
        ));
        assert_eq!(
            d.get("uncertainty"),
            Some(&msgpack_numpy::Item::Float(0.25))
        );
        let Some(msgpack_numpy::Item::Map(t)) = d.get("server_timing") else {
            panic!()
        };
        assert_eq!(
            t.get("prev_total_ms"),
            Some(&msgpack_numpy::Item::Float(3.0))
        );
    }
}
