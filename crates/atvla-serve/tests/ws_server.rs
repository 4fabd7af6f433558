//! End-to-end tests of the websocket server against the stub policy, speaking the wire protocol the way
//! openpi-client does (binary msgpack-numpy frames, metadata first, text frames for errors).

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use atvla_serve::msgpack_numpy::{self, ndarray_value, ArrayData, DType, Dict, Item, NdArray};
use atvla_serve::{Adapter, Server, ServerConfig, StubFailure, StubPolicy};
use futures_util::{SinkExt, StreamExt};
use rmpv::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

type Ws = WebSocketStream<MaybeTlsStream<TcpStream>>;

async fn start(policy: StubPolicy, config: ServerConfig) -> (SocketAddr, Arc<StubPolicy>) {
    let policy = Arc::new(policy);
    let config = ServerConfig { port: 0, ..config };
    let server = Server::bind(config, policy.clone(), Adapter::preset("libero").unwrap())
        .await
        .unwrap();
    let addr = server.local_addr();
    tokio::spawn(server.run());
    (addr, policy)
}

async fn start_default(policy: StubPolicy) -> SocketAddr {
    start(policy, ServerConfig::default()).await.0
}

/// Connects and returns the socket and the metadata message.
async fn connect(addr: SocketAddr) -> (Ws, Dict) {
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{addr}"))
        .await
        .unwrap();
    let meta = match tokio::time::timeout(Duration::from_secs(5), ws.next())
        .await
        .unwrap()
        .unwrap()
        .unwrap()
    {
        Message::Binary(b) => msgpack_numpy::decode_map(&b).unwrap(),
        other => panic!("expected binary metadata first, got {other:?}"),
    };
    (ws, meta)
}

fn arr(shape: &[usize], data: ArrayData) -> Value {
    ndarray_value(&NdArray::new(shape.to_vec(), data).unwrap())
}

fn libero_pairs(state: Vec<f64>) -> Vec<(Value, Value)> {
    let img = ArrayData::U8(vec![128; 224 * 224 * 3]);
    vec![
        (
            Value::from("observation/image"),
            arr(&[224, 224, 3], img.clone()),
        ),
        (
            Value::from("observation/wrist_image"),
            arr(&[224, 224, 3], img),
        ),
        (
            Value::from("observation/state"),
            arr(&[state.len()], ArrayData::F64(state)),
        ),
        (Value::from("prompt"), Value::from("pick up the black bowl")),
    ]
}

fn libero_request() -> Vec<u8> {
    msgpack_numpy::pack(&Value::Map(libero_pairs(vec![0.5; 8])))
}

fn with_replaced(key: &str, value: Value) -> Vec<u8> {
    let mut pairs = libero_pairs(vec![0.5; 8]);
    for (k, v) in pairs.iter_mut() {
        if k.as_str() == Some(key) {
            *v = value.clone();
        }
    }
    msgpack_numpy::pack(&Value::Map(pairs))
}

fn without(key: &str) -> Vec<u8> {
    let mut pairs = libero_pairs(vec![0.5; 8]);
    pairs.retain(|(k, _)| k.as_str() != Some(key));
    msgpack_numpy::pack(&Value::Map(pairs))
}

/// Reads the next data message, skipping control frames: `Ok(reply)` for binary, `Err(text)` for text.
async fn next_reply(ws: &mut Ws) -> Result<Dict, String> {
    loop {
        let msg = tokio::time::timeout(Duration::from_secs(30), ws.next())
            .await
            .expect("reply within 30 s")
            .expect("connection open")
            .expect("no websocket error");
        match msg {
            Message::Binary(b) => return Ok(msgpack_numpy::decode_map(&b).expect("valid reply")),
            Message::Text(t) => return Err(t.to_string()),
            Message::Ping(_) | Message::Pong(_) => continue,
            other => panic!("unexpected message {other:?}"),
        }
    }
}

async fn infer(ws: &mut Ws, request: Vec<u8>) -> Result<Dict, String> {
    ws.send(Message::Binary(request.into())).await.unwrap();
    next_reply(ws).await
}

fn actions(reply: &Dict) -> &NdArray {
    match reply.get("actions") {
        Some(Item::Array(a)) => a,
        other => panic!("actions is not an ndarray: {other:?}"),
    }
}

/// After an error text frame the server must close with 1011.
async fn expect_close_1011(ws: &mut Ws) {
    loop {
        match tokio::time::timeout(Duration::from_secs(5), ws.next())
            .await
            .expect("close within 5 s")
        {
            Some(Ok(Message::Close(Some(frame)))) => {
                assert_eq!(frame.code, CloseCode::Error, "close code 1011");
                return;
            }
            Some(Ok(Message::Close(None))) => panic!("close without a code"),
            Some(Ok(_)) => continue,
            Some(Err(e)) => panic!("websocket error instead of a close: {e}"),
            None => panic!("stream ended without a close frame"),
        }
    }
}

async fn assert_serves(addr: SocketAddr) {
    let (mut ws, _) = connect(addr).await;
    let reply = infer(&mut ws, libero_request())
        .await
        .expect("good request after a bad one");
    assert_eq!(actions(&reply).shape(), &[50, 7]);
}

#[tokio::test]
async fn metadata_first_then_replies_with_actions_and_timing() {
    let addr = start_default(StubPolicy::new(50, 32)).await;
    let (mut ws, meta) = connect(addr).await;
    assert_eq!(meta.get("policy"), Some(&Item::Str("stub".into())));

    let first = infer(&mut ws, libero_request()).await.unwrap();
    let a = actions(&first);
    assert_eq!(a.shape(), &[50, 7]);
    assert_eq!(a.dtype(), DType::F32);
    // Zero normalised actions, no stats: the delta dims get the state (0.5) back, the gripper stays 0.
    let ArrayData::F32(v) = a.data() else {
        unreachable!()
    };
    assert_eq!(&v[..7], &[0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.0]);
    let Some(Item::Map(timing)) = first.get("server_timing") else {
        panic!("server_timing")
    };
    assert!(matches!(timing.get("infer_ms"), Some(Item::Float(_))));
    assert!(
        timing.get("prev_total_ms").is_none(),
        "absent on the first request"
    );
    let Some(Item::Map(pt)) = first.get("policy_timing") else {
        panic!("policy_timing")
    };
    assert!(matches!(pt.get("infer_ms"), Some(Item::Float(_))));
    // Diagnostics travel as top-level keys.
    let Some(Item::Map(stub)) = first.get("stub") else {
        panic!("diagnostics")
    };
    assert_eq!(stub.get("state_dim"), Some(&Item::Int(8)));
    assert_eq!(
        stub.get("cameras"),
        Some(&Item::List(vec![
            Item::Bool(true),
            Item::Bool(true),
            Item::Bool(false)
        ]))
    );

    let second = infer(&mut ws, libero_request()).await.unwrap();
    let Some(Item::Map(timing)) = second.get("server_timing") else {
        panic!()
    };
    assert!(matches!(timing.get("prev_total_ms"), Some(Item::Float(x)) if *x > 0.0));
}

#[tokio::test]
async fn health_check_and_plain_http() {
    let addr = start_default(StubPolicy::default()).await;
    let mut s = TcpStream::connect(addr).await.unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut buf = String::new();
    s.read_to_string(&mut buf).await.unwrap();
    assert!(buf.starts_with("HTTP/1.1 200"), "{buf}");
    assert!(buf.ends_with("\r\n\r\nOK\n"), "{buf:?}");
    // A plain GET elsewhere is not a websocket upgrade: refused, server unaffected.
    let mut s = TcpStream::connect(addr).await.unwrap();
    s.write_all(b"GET / HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut buf = String::new();
    s.read_to_string(&mut buf).await.unwrap();
    assert!(buf.starts_with("HTTP/1.1 4"), "{buf}");
    assert_serves(addr).await;
}

#[tokio::test]
async fn websocket_on_any_path() {
    let addr = start_default(StubPolicy::default()).await;
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{addr}/some/path"))
        .await
        .unwrap();
    assert!(matches!(ws.next().await, Some(Ok(Message::Binary(_)))));
}

#[tokio::test]
async fn several_clients_at_once() {
    let (addr, policy) = start(
        StubPolicy::new(50, 32).with_sleep(Duration::from_millis(20)),
        ServerConfig {
            max_concurrent_inferences: 2,
            ..ServerConfig::default()
        },
    )
    .await;
    let mut tasks = Vec::new();
    for _ in 0..8 {
        tasks.push(tokio::spawn(async move {
            let (mut ws, _) = connect(addr).await;
            for _ in 0..5 {
                let reply = infer(&mut ws, libero_request()).await.unwrap();
                assert_eq!(actions(&reply).shape(), &[50, 7]);
            }
        }));
    }
    for t in tasks {
        t.await.unwrap();
    }
    assert_eq!(policy.calls(), 40);
}

#[tokio::test]
async fn request_while_another_computes() {
    let addr = start_default(StubPolicy::new(50, 32).with_sleep(Duration::from_millis(1500))).await;
    let (mut a, _) = connect(addr).await;
    a.send(Message::Binary(libero_request().into()))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;
    // While A computes, a new client connects and gets its metadata at once.
    let t = Instant::now();
    let (mut b, _) = connect(addr).await;
    assert!(
        t.elapsed() < Duration::from_millis(1000),
        "accept is not blocked by inference"
    );
    b.send(Message::Binary(libero_request().into()))
        .await
        .unwrap();
    let ra = next_reply(&mut a).await.unwrap();
    let rb = next_reply(&mut b).await.unwrap();
    assert_eq!(actions(&ra).shape(), &[50, 7]);
    assert_eq!(actions(&rb).shape(), &[50, 7]);
    // One inference at a time by default: B waited for A's slot.
    let Some(Item::Map(timing)) = rb.get("server_timing") else {
        panic!()
    };
    let Some(Item::Float(queue_ms)) = timing.get("queue_ms") else {
        panic!()
    };
    assert!(*queue_ms > 800.0, "queue_ms = {queue_ms}");
}

#[tokio::test]
async fn pings_are_answered_during_inference() {
    let addr = start_default(StubPolicy::new(50, 32).with_sleep(Duration::from_millis(2000))).await;
    let (mut ws, _) = connect(addr).await;
    ws.send(Message::Binary(libero_request().into()))
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let t = Instant::now();
    ws.send(Message::Ping(b"keepalive".to_vec().into()))
        .await
        .unwrap();
    match tokio::time::timeout(Duration::from_secs(5), ws.next())
        .await
        .unwrap()
        .unwrap()
        .unwrap()
    {
        Message::Pong(p) => assert_eq!(&p[..], b"keepalive"),
        other => panic!("expected a pong before the reply, got {other:?}"),
    }
    assert!(
        t.elapsed() < Duration::from_millis(1000),
        "pong took {:?}",
        t.elapsed()
    );
    assert_eq!(
        actions(&next_reply(&mut ws).await.unwrap()).shape(),
        &[50, 7]
    );
}

#[tokio::test]
async fn bad_requests_get_an_error_and_the_server_survives() {
    let addr = start(
        StubPolicy::default(),
        ServerConfig {
            max_message_bytes: 2 << 20,
            ..ServerConfig::default()
        },
    )
    .await
    .0;
    let big_endian = {
        let mut m = match arr(&[8], ArrayData::F64(vec![0.0; 8])) {
            Value::Map(m) => m,
            _ => unreachable!(),
        };
        m[2].1 = Value::from(">f8");
        Value::Map(m)
    };
    let str_keyed = Value::Map(vec![
        (Value::from("__ndarray__"), Value::Boolean(true)),
        (Value::from("data"), Value::Binary(vec![0; 64])),
        (Value::from("dtype"), Value::from("<f8")),
        (Value::from("shape"), Value::Array(vec![Value::from(8)])),
    ]);
    let short_data = {
        let mut m = match arr(&[8], ArrayData::F64(vec![0.0; 8])) {
            Value::Map(m) => m,
            _ => unreachable!(),
        };
        m[1].1 = Value::Binary(vec![0; 60]);
        Value::Map(m)
    };
    let huge_header = Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(vec![0; 16])),
        (Value::Binary(b"dtype".to_vec()), Value::from("|u1")),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(vec![Value::from(20000), Value::from(20000), Value::from(3)]),
        ),
    ]);
    let cases: Vec<(&str, Vec<u8>, &str)> =
        vec![
        (
            "garbage bytes",
            b"\xde\xad\xbe\xef not msgpack".to_vec(),
            "malformed msgpack",
        ),
        (
            "not a map",
            msgpack_numpy::pack(&Value::from(42)),
            "expected a msgpack map",
        ),
        ("empty frame", vec![], "malformed msgpack"),
        (
            "wrong image dtype",
            with_replaced(
                "observation/image",
                arr(&[224, 224, 3], ArrayData::I64(vec![0; 224 * 224 * 3])),
            ),
            "unsupported image dtype <i8",
        ),
        (
            "wrong image shape",
            with_replaced(
                "observation/image",
                arr(&[224, 224, 4], ArrayData::U8(vec![0; 224 * 224 * 4])),
            ),
            "RGB image",
        ),
        (
            "wrong state length",
            with_replaced("observation/state", arr(&[7], ArrayData::F64(vec![0.0; 7]))),
            "expected 8 state values, got 7",
        ),
        (
            "NaN state",
            with_replaced(
                "observation/state",
                arr(
                    &[8],
                    ArrayData::F64(vec![0.0, f64::NAN, 0., 0., 0., 0., 0., 0.]),
                ),
            ),
            "must be finite",
        ),
        (
            "missing key",
            without("observation/wrist_image"),
            "missing key 'observation/wrist_image'",
        ),
        ("missing prompt", without("prompt"), "missing key 'prompt'"),
        (
            "big-endian state",
            with_replaced("observation/state", big_endian),
            "big-endian",
        ),
        (
            "str-keyed ndarray",
            with_replaced("observation/state", str_keyed),
            "bin keys",
        ),
        (
            "short ndarray data",
            with_replaced("observation/state", short_data),
            "needs 64",
        ),
        (
            "float image above 1",
            with_replaced(
                "observation/wrist_image",
                arr(&[8, 8, 3], ArrayData::F32(vec![1.25; 8 * 8 * 3])),
            ),
            "'observation/wrist_image': float image value 1.25 at index 0 is outside [0, 1]",
        ),
        (
            "NaN image",
            with_replaced(
                "observation/image",
                arr(&[8, 8, 3], ArrayData::F64(vec![f64::NAN; 8 * 8 * 3])),
            ),
            "'observation/image': float image value NaN at index 0 is not finite",
        ),
        (
            "zero-sized image",
            with_replaced("observation/image", arr(&[0, 224, 3], ArrayData::U8(vec![]))),
            "'observation/image': empty image",
        ),
        (
            "20000x20000 header over a tiny payload",
            with_replaced("observation/image", huge_header),
            "'observation/image': image of 20000x20000 has more than the 16777216 pixels allowed",
        ),
    ];
    for (name, bytes, expected) in cases {
        let (mut ws, _) = connect(addr).await;
        let err = infer(&mut ws, bytes).await.expect_err(name);
        assert!(err.contains(expected), "{name}: {err:?} lacks {expected:?}");
        expect_close_1011(&mut ws).await;
        assert_serves(addr).await;
    }

    // A text frame is not a request.
    let (mut ws, _) = connect(addr).await;
    ws.send(Message::Text("hello".into())).await.unwrap();
    let err = next_reply(&mut ws).await.expect_err("text frame");
    assert!(err.contains("text frames are not accepted"), "{err}");
    expect_close_1011(&mut ws).await;
    assert_serves(addr).await;

    // Oversized message: refused without reading it whole; the connection ends (with the error text
    // when the client gets to read it before the close).
    let (mut ws, _) = connect(addr).await;
    let _ = ws.send(Message::Binary(vec![0u8; 4 << 20].into())).await;
    match tokio::time::timeout(Duration::from_secs(10), ws.next())
        .await
        .expect("server reacts")
    {
        Some(Ok(Message::Text(t))) => assert!(t.contains("larger than the server's limit"), "{t}"),
        Some(Ok(Message::Close(_))) | Some(Err(_)) | None => {}
        Some(Ok(other)) => panic!("unexpected {other:?}"),
    }
    assert_serves(addr).await;
}

#[tokio::test]
async fn disconnect_mid_inference_leaves_the_server_working() {
    let (addr, policy) = start(
        StubPolicy::new(50, 32).with_sleep(Duration::from_millis(500)),
        ServerConfig::default(),
    )
    .await;
    for _ in 0..3 {
        let (mut ws, _) = connect(addr).await;
        ws.send(Message::Binary(libero_request().into()))
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(100)).await;
        drop(ws);
    }
    assert_serves(addr).await;
    // The first abandoned inference runs to completion (it cannot be interrupted); the two requests
    // queued behind it belonged to clients that left, so they never reach the model.
    assert_eq!(policy.calls(), 2);
}

#[tokio::test]
async fn policy_errors_and_panics_are_reported() {
    let addr =
        start_default(StubPolicy::default().with_failure(StubFailure::Error("boom".into()))).await;
    let (mut ws, _) = connect(addr).await;
    let err = infer(&mut ws, libero_request()).await.unwrap_err();
    assert!(err.contains("inference failed: boom"), "{err}");
    expect_close_1011(&mut ws).await;

    let addr = start_default(StubPolicy::default().with_failure(StubFailure::Panic)).await;
    for _ in 0..2 {
        let (mut ws, _) = connect(addr).await;
        let err = infer(&mut ws, libero_request()).await.unwrap_err();
        assert!(err.contains("panicked"), "{err}");
        expect_close_1011(&mut ws).await;
    }
}

#[tokio::test]
async fn request_timeout() {
    let addr = start(
        StubPolicy::new(50, 32).with_sleep(Duration::from_millis(1500)),
        ServerConfig {
            request_timeout: Some(Duration::from_millis(300)),
            ..ServerConfig::default()
        },
    )
    .await
    .0;
    let (mut ws, _) = connect(addr).await;
    let t = Instant::now();
    let err = infer(&mut ws, libero_request()).await.unwrap_err();
    assert!(err.contains("timed out after 0.3 s"), "{err}");
    assert!(t.elapsed() < Duration::from_millis(1400));
    expect_close_1011(&mut ws).await;
}

#[tokio::test]
async fn api_key_is_checked_at_upgrade() {
    let addr = start(
        StubPolicy::default(),
        ServerConfig {
            api_key: Some("s3cret".into()),
            ..ServerConfig::default()
        },
    )
    .await
    .0;
    for header in [None, Some("Api-Key wrong")] {
        let mut req = format!("ws://{addr}").into_client_request().unwrap();
        if let Some(h) = header {
            req.headers_mut()
                .insert("Authorization", h.parse().unwrap());
        }
        match tokio_tungstenite::connect_async(req).await {
            Err(tokio_tungstenite::tungstenite::Error::Http(resp)) => {
                assert_eq!(resp.status(), 401)
            }
            other => panic!("expected HTTP 401, got {:?}", other.map(|_| ())),
        }
    }
    let mut req = format!("ws://{addr}").into_client_request().unwrap();
    req.headers_mut()
        .insert("Authorization", "Api-Key s3cret".parse().unwrap());
    let (mut ws, _) = tokio_tungstenite::connect_async(req).await.unwrap();
    assert!(matches!(ws.next().await, Some(Ok(Message::Binary(_)))));
    assert!(infer(&mut ws, libero_request()).await.is_ok());
}

#[tokio::test]
async fn connection_limit() {
    let addr = start(
        StubPolicy::default(),
        ServerConfig {
            max_connections: 1,
            ..ServerConfig::default()
        },
    )
    .await
    .0;
    let (ws, _) = connect(addr).await;
    match tokio_tungstenite::connect_async(format!("ws://{addr}")).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(resp)) => assert_eq!(resp.status(), 503),
        other => panic!("expected HTTP 503, got {:?}", other.map(|_| ())),
    }
    drop(ws);
    // The slot frees once the server notices the close.
    let t = Instant::now();
    loop {
        match tokio_tungstenite::connect_async(format!("ws://{addr}")).await {
            Ok(_) => break,
            Err(_) if t.elapsed() < Duration::from_secs(5) => {
                tokio::time::sleep(Duration::from_millis(50)).await
            }
            Err(e) => panic!("slot never freed: {e}"),
        }
    }
}

#[tokio::test]
async fn pipelined_request_is_refused() {
    // A slow policy, so that the second request surely arrives before the first reply.
    let addr = start_default(StubPolicy::new(50, 32).with_sleep(Duration::from_millis(300))).await;
    let (mut ws, _) = connect(addr).await;
    ws.send(Message::Binary(libero_request().into()))
        .await
        .unwrap();
    ws.send(Message::Binary(libero_request().into()))
        .await
        .unwrap();
    let err = next_reply(&mut ws)
        .await
        .expect_err("one request in flight per connection");
    assert!(err.contains("one request in flight"), "{err}");
    expect_close_1011(&mut ws).await;
    assert_serves(addr).await;
}

#[tokio::test]
async fn aloha_preset_over_the_wire() {
    let policy = Arc::new(StubPolicy::new(50, 32));
    let config = ServerConfig {
        port: 0,
        ..ServerConfig::default()
    };
    let server = Server::bind(config, policy, Adapter::preset("aloha").unwrap())
        .await
        .unwrap();
    let addr = server.local_addr();
    tokio::spawn(server.run());
    let (mut ws, meta) = connect(addr).await;
    assert!(matches!(meta.get("reset_pose"), Some(Item::List(v)) if v.len() == 6));
    // openpi's ALOHA client sends CHW uint8 images in a nested "images" map; cam_left_wrist absent.
    let chw = || arr(&[3, 224, 224], ArrayData::U8(vec![9; 3 * 224 * 224]));
    let images = Value::Map(vec![
        (Value::from("cam_high"), chw()),
        (Value::from("cam_low"), chw()),
        (Value::from("cam_right_wrist"), chw()),
    ]);
    let request = Value::Map(vec![
        (Value::from("images"), images),
        (
            Value::from("state"),
            arr(&[14], ArrayData::F64(vec![0.0; 14])),
        ),
        (Value::from("prompt"), Value::from("fold the towel")),
    ]);
    let reply = infer(&mut ws, msgpack_numpy::pack(&request)).await.unwrap();
    assert_eq!(actions(&reply).shape(), &[50, 14]);
    let Some(Item::Map(stub)) = reply.get("stub") else {
        panic!("diagnostics")
    };
    assert_eq!(
        stub.get("cameras"),
        Some(&Item::List(vec![
            Item::Bool(true),
            Item::Bool(false),
            Item::Bool(true)
        ]))
    );
}

#[tokio::test]
async fn full_resolution_frames_are_served() {
    // LIBERO renders 256×256 (openpi's client resizes to 224 before sending; ours need not), and a
    // wrist camera at 480×640 CHW float in [0, 1]: both are accepted as they are.
    let addr = start_default(StubPolicy::new(10, 32)).await;
    let (mut ws, _) = connect(addr).await;
    let mut pairs = libero_pairs(vec![0.5; 8]);
    pairs[0].1 = arr(&[256, 256, 3], ArrayData::U8(vec![7; 256 * 256 * 3]));
    pairs[1].1 = arr(&[3, 480, 640], ArrayData::F32(vec![0.25; 3 * 480 * 640]));
    let reply = infer(&mut ws, msgpack_numpy::pack(&Value::Map(pairs)))
        .await
        .expect("a full-resolution request is served");
    assert_eq!(actions(&reply).shape(), &[10, 7]);
}
