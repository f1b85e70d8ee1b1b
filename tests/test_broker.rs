//! The test broker of `tests/support/broker.rs` on its own: its framing (pure functions over
//! byte buffers) and its behaviour against raw clients (this file's, speaking through the same
//! codec) and rumqttc clients (the `Operator` the other MQTT tests use): retained messages,
//! wildcards, the last will, keep-alive, take-over, QoS 1 and 2, persistent sessions, the
//! in-flight window and queue bound, malformed and oversize packets.

mod support;

use rumqttc::{AsyncClient, MqttOptions, QoS};
use std::time::Duration;
use support::broker::{
    decode, decode_limited, encode, encode_remaining_length, topic_matches, valid_topic_filter,
    Broker, Connect, Error, Limits, Packet, Publish, Will, MAX_PACKET_SIZE,
};
use support::{OpMsg, Operator};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::time::{timeout, Instant};

const T: Duration = Duration::from_secs(3);

fn bytes(p: &Packet) -> Vec<u8> {
    let mut out = Vec::new();
    encode(p, &mut out);
    out
}

fn publish(topic: &str, qos: u8, pid: u16, retain: bool, payload: &[u8]) -> Packet {
    Packet::Publish(Publish {
        dup: false,
        qos,
        retain,
        topic: topic.into(),
        pid,
        payload: payload.into(),
    })
}

fn connect(id: &str) -> Connect {
    Connect {
        clean_session: true,
        keep_alive: 30,
        client_id: id.into(),
        will: None,
        username: None,
        password: None,
    }
}

// ------------------------------------------------------------------------------------------
// Framing
// ------------------------------------------------------------------------------------------

#[test]
fn remaining_length_examples_from_the_standard() {
    // Table 2.4 of MQTT 3.1.1, with the bounds of each encoded size.
    let cases: [(usize, &[u8]); 8] = [
        (0, &[0x00]),
        (127, &[0x7f]),
        (128, &[0x80, 0x01]),
        (16_383, &[0xff, 0x7f]),
        (16_384, &[0x80, 0x80, 0x01]),
        (2_097_151, &[0xff, 0xff, 0x7f]),
        (2_097_152, &[0x80, 0x80, 0x80, 0x01]),
        (268_435_455, &[0xff, 0xff, 0xff, 0x7f]),
    ];
    for (len, want) in cases {
        let mut out = Vec::new();
        encode_remaining_length(len, &mut out);
        assert_eq!(out, want, "{len}");
        // Read back from a PUBLISH header: incomplete until the body is there; the body of
        // a PUBLISH with that remaining length decodes.
        let mut packet = vec![0x30];
        packet.extend_from_slice(want);
        if len > 0 {
            assert_eq!(decode_limited(&packet, usize::MAX), Ok(None), "{len}");
        }
        if (3..=MAX_PACKET_SIZE).contains(&len) {
            packet.extend_from_slice(&[0, 1, b't']);
            packet.resize(1 + want.len() + len, 0);
            let (p, n) = decode(&packet).expect("valid").expect("complete");
            assert_eq!(n, packet.len());
            assert!(matches!(p, Packet::Publish(p) if p.payload.len() == len - 3));
        }
    }
    // A fifth length byte is malformed, whatever follows, and as soon as it is due.
    assert!(matches!(
        decode(&[0x30, 0xff, 0xff, 0xff, 0xff, 0x01]),
        Err(Error::Malformed(_))
    ));
    assert!(matches!(
        decode(&[0x30, 0xff, 0xff, 0xff, 0xff]),
        Err(Error::Malformed(_))
    ));
    // Three continuation bytes so far: incomplete (a fourth may end it).
    assert_eq!(decode(&[0x30, 0xff, 0xff, 0xff]), Ok(None));
}

#[test]
fn every_packet_kind_round_trips_and_every_prefix_is_incomplete() {
    let will = Will {
        topic: "odbot/x/status".into(),
        payload: br#"{"state":"offline"}"#.to_vec(),
        qos: 1,
        retain: true,
    };
    let packets = vec![
        Packet::Connect(Connect {
            clean_session: false,
            keep_alive: 5,
            client_id: "odbot-x".into(),
            will: Some(will),
            username: Some("operator".into()),
            password: Some(b"secret".to_vec()),
        }),
        Packet::Connect(connect("")),
        Packet::ConnAck {
            session_present: true,
            code: 0,
        },
        publish("a/b", 0, 0, false, b""),
        publish("a/b", 1, 7, true, b"payload"),
        Packet::Publish(Publish {
            dup: true,
            qos: 2,
            retain: false,
            topic: "\u{e9}/\u{1f916}".into(),
            pid: 65_535,
            payload: vec![0u8; 70_000].into(),
        }),
        Packet::PubAck(1),
        Packet::PubRec(2),
        Packet::PubRel(3),
        Packet::PubComp(4),
        Packet::Subscribe {
            pid: 5,
            filters: vec![("a/+/c".into(), 0), ("#".into(), 2)],
        },
        Packet::SubAck {
            pid: 5,
            codes: vec![0, 1, 2, 0x80],
        },
        Packet::Unsubscribe {
            pid: 6,
            filters: vec!["a/+/c".into(), "#".into()],
        },
        Packet::UnsubAck(6),
        Packet::PingReq,
        Packet::PingResp,
        Packet::Disconnect,
    ];
    let mut stream = Vec::new();
    for p in &packets {
        let b = bytes(p);
        assert_eq!(decode(&b), Ok(Some((p.clone(), b.len()))), "{p:?}");
        for cut in 0..b.len() {
            assert_eq!(decode(&b[..cut]), Ok(None), "{p:?} cut at {cut}");
        }
        stream.extend_from_slice(&b);
    }
    // Back to back in one buffer, each decoded with the length it takes.
    let mut at = 0;
    for p in &packets {
        let (got, n) = decode(&stream[at..]).expect("valid").expect("complete");
        assert_eq!(&got, p);
        at += n;
    }
    assert_eq!(at, stream.len());
}

#[test]
fn an_oversize_packet_is_refused_from_its_header_alone() {
    // The header of a 2 MiB PUBLISH, without its body: refused before any of it arrives.
    let mut b = vec![0x30];
    encode_remaining_length(2 << 20, &mut b);
    assert_eq!(
        decode(&b),
        Err(Error::TooLarge {
            len: 2 << 20,
            max: MAX_PACKET_SIZE
        })
    );
    // The limit itself is accepted.
    let payload = vec![0u8; MAX_PACKET_SIZE - 2 - 3];
    let p = publish("a/b", 0, 0, false, &payload);
    let b = bytes(&p);
    assert_eq!(decode(&b), Ok(Some((p, b.len()))));
    assert!(matches!(
        decode_limited(&b, MAX_PACKET_SIZE - 1),
        Err(Error::TooLarge { .. })
    ));
}

#[test]
fn malformed_packets_are_errors_not_panics() {
    let connect_body = |flags: u8| {
        let mut b = vec![0x10, 0];
        b.extend_from_slice(&[0, 4, b'M', b'Q', b'T', b'T', 4, flags, 0, 30, 0, 1, b'x']);
        b[1] = (b.len() - 2) as u8;
        b
    };
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("reserved type 0", vec![0x00, 0x00]),
        ("reserved type 15", vec![0xf0, 0x00]),
        ("SUBSCRIBE with flags 0", vec![0x80, 0x05, 0, 1, 0, 1, b'a']),
        ("PUBACK with flags", vec![0x41, 0x02, 0, 1]),
        ("PUBLISH QoS 3", vec![0x36, 0x05, 0, 1, b'a', 0, 1]),
        ("DUP on QoS 0", vec![0x38, 0x03, 0, 1, b'a']),
        ("wildcard in a topic name", vec![0x30, 0x03, 0, 1, b'#']),
        ("empty topic name", vec![0x30, 0x02, 0, 0]),
        ("topic not UTF-8", vec![0x30, 0x04, 0, 2, 0xff, 0xfe]),
        ("U+0000 in a topic", vec![0x30, 0x04, 0, 2, b'a', 0]),
        ("string past the end", vec![0x30, 0x03, 0, 9, b'a']),
        ("packet id 0", vec![0x32, 0x05, 0, 1, b'a', 0, 0]),
        ("PUBACK too long", vec![0x40, 0x03, 0, 1, 0]),
        ("PUBACK too short", vec![0x40, 0x01, 0]),
        ("PINGREQ with a body", vec![0xc0, 0x01, 0]),
        ("SUBSCRIBE without filters", vec![0x82, 0x02, 0, 1]),
        ("SUBSCRIBE QoS 3", vec![0x82, 0x06, 0, 1, 0, 1, b'a', 3]),
        (
            "SUBSCRIBE reserved bits",
            vec![0x82, 0x06, 0, 1, 0, 1, b'a', 0x10],
        ),
        ("UNSUBSCRIBE without filters", vec![0xa2, 0x02, 0, 1]),
        (
            "invalid filter",
            vec![0x82, 0x08, 0, 1, 0, 3, b'a', b'#', b'b', 0],
        ),
        (
            "invalid filter to unsubscribe",
            vec![0xa2, 0x06, 0, 1, 0, 2, b'a', b'+'],
        ),
        ("CONNECT reserved flag", connect_body(0b0000_0011)),
        ("will QoS without a will", connect_body(0b0000_1010)),
        ("password without a user name", connect_body(0b0100_0010)),
        ("will flag but no will fields", connect_body(0b0000_0110)),
        (
            "unknown protocol name",
            vec![0x10, 0x0a, 0, 4, b'H', b'T', b'T', b'P', 4, 2, 0, 30],
        ),
    ];
    for (what, b) in cases {
        assert!(
            matches!(decode(&b), Err(Error::Malformed(_))),
            "{what}: {:?}",
            decode(&b)
        );
    }
    // MQTT 3.1 and MQTT 5 are refused with their level, for CONNACK 0x01.
    let mut v31 = vec![0x10, 0x00];
    v31.extend_from_slice(&[
        0, 6, b'M', b'Q', b'I', b's', b'd', b'p', 3, 2, 0, 30, 0, 1, b'x',
    ]);
    v31[1] = (v31.len() - 2) as u8;
    assert_eq!(decode(&v31), Err(Error::UnsupportedProtocolLevel(3)));
    let mut v5 = connect_body(0b10);
    v5[8] = 5;
    assert_eq!(decode(&v5), Err(Error::UnsupportedProtocolLevel(5)));
    // Arbitrary bytes never panic.
    let mut x: u32 = 12345;
    for _ in 0..20_000 {
        let mut b = Vec::new();
        for _ in 0..(x % 24) {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            b.push(x as u8);
        }
        let _ = decode(&b);
        x = x.wrapping_add(1);
    }
}

#[test]
fn topic_filters_match_as_the_standard_says() {
    let cases = [
        ("sport/tennis/player1/#", "sport/tennis/player1", true),
        (
            "sport/tennis/player1/#",
            "sport/tennis/player1/ranking",
            true,
        ),
        (
            "sport/tennis/player1/#",
            "sport/tennis/player1/score/wimbledon",
            true,
        ),
        ("sport/#", "sport", true),
        ("#", "a/b/c", true),
        ("sport/tennis/+", "sport/tennis/player1", true),
        ("sport/tennis/+", "sport/tennis/player1/ranking", false),
        ("sport/+", "sport", false),
        ("sport/+", "sport/", true),
        ("+/+", "/finance", true),
        ("/+", "/finance", true),
        ("+", "/finance", false),
        ("odbot/x/+", "odbot/x/status", true),
        ("odbot/x/+", "odbot/x/cmd/drive", false),
        ("odbot/x/cmd/#", "odbot/x/cmd/drive", true),
        ("a/b", "a/b", true),
        ("a/b", "a/b/c", false),
        ("a/b/c", "a/b", false),
        ("#", "$SYS/broker", false),
        ("+/broker", "$SYS/broker", false),
        ("$SYS/#", "$SYS/broker", true),
    ];
    for (f, t, want) in cases {
        assert!(valid_topic_filter(f), "{f}");
        assert_eq!(topic_matches(f, t), want, "{f} vs {t}");
    }
    for bad in ["", "a/#/b", "a#", "a/b+", "+a/b", "##"] {
        assert!(!valid_topic_filter(bad), "{bad}");
    }
}

// ------------------------------------------------------------------------------------------
// Raw clients
// ------------------------------------------------------------------------------------------

/// A client speaking through the broker's own codec, to see and send exactly what goes over
/// the wire.
struct Raw {
    stream: TcpStream,
    buf: Vec<u8>,
}

#[derive(Debug, PartialEq)]
enum Recv {
    Packet(Packet),
    Timeout,
    Closed,
}

impl Raw {
    async fn open(port: u16) -> Raw {
        let stream = TcpStream::connect(("127.0.0.1", port))
            .await
            .expect("connect to the test broker");
        Raw {
            stream,
            buf: Vec::new(),
        }
    }

    /// Opens, sends `c`, expects a CONNACK with code 0; returns its session-present flag.
    async fn connect(port: u16, c: Connect) -> (Raw, bool) {
        let mut r = Raw::open(port).await;
        r.send(&Packet::Connect(c)).await;
        match r.recv(T).await {
            Recv::Packet(Packet::ConnAck {
                session_present,
                code: 0,
            }) => (r, session_present),
            other => panic!("no CONNACK: {other:?}"),
        }
    }

    async fn send(&mut self, p: &Packet) {
        self.send_bytes(&bytes(p)).await;
    }

    async fn send_bytes(&mut self, b: &[u8]) {
        self.stream.write_all(b).await.expect("write to the broker");
    }

    async fn recv(&mut self, within: Duration) -> Recv {
        let deadline = Instant::now() + within;
        loop {
            if let Some((p, n)) = decode(&self.buf).expect("the broker sends valid packets") {
                self.buf.drain(..n);
                return Recv::Packet(p);
            }
            let mut chunk = [0u8; 4096];
            match tokio::time::timeout_at(deadline, self.stream.read(&mut chunk)).await {
                Err(_) => return Recv::Timeout,
                Ok(Ok(0)) | Ok(Err(_)) => return Recv::Closed,
                Ok(Ok(n)) => self.buf.extend_from_slice(&chunk[..n]),
            }
        }
    }

    async fn packet(&mut self) -> Packet {
        match self.recv(T).await {
            Recv::Packet(p) => p,
            other => panic!("expected a packet: {other:?}"),
        }
    }

    /// The next PUBLISH (nothing else may come first).
    async fn publish(&mut self) -> Publish {
        match self.packet().await {
            Packet::Publish(p) => p,
            other => panic!("expected a PUBLISH: {other:?}"),
        }
    }

    async fn subscribe(&mut self, pid: u16, filters: &[(&str, u8)]) -> Vec<u8> {
        let filters = filters.iter().map(|&(f, q)| (f.to_string(), q)).collect();
        self.send(&Packet::Subscribe { pid, filters }).await;
        match self.packet().await {
            Packet::SubAck { pid: p, codes } if p == pid => codes,
            other => panic!("expected SUBACK {pid}: {other:?}"),
        }
    }

    /// Nothing arrives for a while (the connection stays open).
    async fn quiet(&mut self, within: Duration) {
        assert_eq!(self.recv(within).await, Recv::Timeout);
    }

    /// The broker closes the connection within `within` (packets before that are skipped).
    async fn closed_within(&mut self, within: Duration) -> bool {
        let deadline = Instant::now() + within;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.recv(left).await {
                Recv::Closed => return true,
                Recv::Timeout => return false,
                Recv::Packet(_) => {}
            }
        }
    }
}

fn with_will(id: &str, topic: &str, payload: &[u8], qos: u8, retain: bool) -> Connect {
    Connect {
        will: Some(Will {
            topic: topic.into(),
            payload: payload.to_vec(),
            qos,
            retain,
        }),
        ..connect(id)
    }
}

// ------------------------------------------------------------------------------------------
// The broker
// ------------------------------------------------------------------------------------------

#[tokio::test]
async fn retained_messages_are_delivered_on_subscribe_and_an_empty_one_deletes() {
    let broker = Broker::start().expect("broker");
    let port = broker.port();
    let mut live = Operator::connect(port, "live").await;
    live.subscribe("r/#").await;
    let publisher = Operator::connect(port, "publisher").await;
    publisher
        .client
        .publish("r/1", QoS::AtLeastOnce, true, "first")
        .await
        .expect("queued");
    publisher
        .client
        .publish("r/1", QoS::AtLeastOnce, true, "second")
        .await
        .expect("queued");
    // Forwarded to a subscriber that was already there with retain = 0.
    assert_eq!(
        live.next_on("r/1", T).await,
        Some((b"first".to_vec(), false))
    );
    assert_eq!(
        live.next_on("r/1", T).await,
        Some((b"second".to_vec(), false))
    );

    // A new subscription gets the latest retained message, with retain = 1, after its SUBACK
    // (`Operator::subscribe` skips what comes before the SUBACK).
    let mut late = Operator::connect(port, "late").await;
    late.subscribe("r/+").await;
    assert_eq!(
        late.next_on("r/1", T).await,
        Some((b"second".to_vec(), true))
    );
    assert!(late
        .next_on("r/1", Duration::from_millis(200))
        .await
        .is_none());
    // Subscribing again to the same filter sends it again.
    late.subscribe("r/+").await;
    assert_eq!(
        late.next_on("r/1", T).await,
        Some((b"second".to_vec(), true))
    );

    // An empty retained payload deletes it, and is forwarded as usual.
    publisher
        .client
        .publish("r/1", QoS::AtLeastOnce, true, Vec::new())
        .await
        .expect("queued");
    assert_eq!(live.next_on("r/1", T).await, Some((Vec::new(), false)));
    let mut later = Operator::connect(port, "later").await;
    later.subscribe("r/#").await;
    assert!(later
        .next_on("r/1", Duration::from_millis(300))
        .await
        .is_none());
}

#[tokio::test]
async fn wildcards_route_and_overlapping_subscriptions_deliver_once_at_the_highest_qos() {
    let broker = Broker::start().expect("broker");
    let port = broker.port();
    let (mut sub, _) = Raw::connect(port, connect("sub")).await;
    assert_eq!(
        sub.subscribe(1, &[("w/+/x", 0), ("w/#", 1), ("q2", 2)])
            .await,
        vec![0, 1, 2]
    );
    let (mut publ, _) = Raw::connect(port, connect("pub")).await;
    for (i, topic) in ["w/a/x", "w/a/b/x", "other/x", "w", "$SYS/w", "q2"]
        .iter()
        .enumerate()
    {
        let pid = i as u16 + 1;
        publ.send(&publish(topic, 2, pid, false, topic.as_bytes()))
            .await;
        assert_eq!(publ.packet().await, Packet::PubRec(pid));
        publ.send(&Packet::PubRel(pid)).await;
        assert_eq!(publ.packet().await, Packet::PubComp(pid));
    }
    // w/a/x matches both w/+/x (QoS 0) and w/# (QoS 1): one copy at QoS 1 ([MQTT-3.3.5-1];
    // the standard also allows one copy per matching subscription).
    let p = sub.publish().await;
    assert_eq!(
        (&*p.topic, p.qos, p.retain, p.dup),
        ("w/a/x", 1, false, false)
    );
    sub.send(&Packet::PubAck(p.pid)).await;
    let p = sub.publish().await;
    assert_eq!((&*p.topic, p.qos), ("w/a/b/x", 1));
    sub.send(&Packet::PubAck(p.pid)).await;
    // `w/#` matches its parent `w`.
    let p = sub.publish().await;
    assert_eq!((&*p.topic, p.qos), ("w", 1));
    sub.send(&Packet::PubAck(p.pid)).await;
    // other/x and $SYS/w are not delivered; q2 at QoS 2 (granted 2, published at 2).
    let p = sub.publish().await;
    assert_eq!((&*p.topic, p.qos), ("q2", 2));
    sub.send(&Packet::PubRec(p.pid)).await;
    assert_eq!(sub.packet().await, Packet::PubRel(p.pid));
    sub.send(&Packet::PubComp(p.pid)).await;
    sub.quiet(Duration::from_millis(200)).await;

    // After UNSUBSCRIBE of w/#, only w/+/x is left, at QoS 0.
    sub.send(&Packet::Unsubscribe {
        pid: 9,
        filters: vec!["w/#".into()],
    })
    .await;
    assert_eq!(sub.packet().await, Packet::UnsubAck(9));
    publ.send(&publish("w/a/b/x", 1, 20, false, b"no")).await;
    publ.send(&publish("w/b/x", 1, 21, false, b"yes")).await;
    assert_eq!(publ.packet().await, Packet::PubAck(20));
    assert_eq!(publ.packet().await, Packet::PubAck(21));
    let p = sub.publish().await;
    assert_eq!(
        (&*p.topic, p.qos, p.pid, &*p.payload),
        ("w/b/x", 0, 0, &b"yes"[..])
    );
    sub.quiet(Duration::from_millis(200)).await;
    // PINGREQ, PINGRESP.
    sub.send(&Packet::PingReq).await;
    assert_eq!(sub.packet().await, Packet::PingResp);
}

#[tokio::test]
async fn the_last_will_is_published_when_a_client_vanishes_but_not_after_disconnect() {
    let broker = Broker::start().expect("broker");
    let port = broker.port();
    let (mut watcher, _) = Raw::connect(port, connect("watcher")).await;
    assert_eq!(watcher.subscribe(1, &[("will/#", 2)]).await, vec![2]);

    // A clean goodbye: no will.
    let (mut polite, _) =
        Raw::connect(port, with_will("polite", "will/polite", b"gone", 1, true)).await;
    polite.send(&Packet::Disconnect).await;
    assert!(polite.closed_within(T).await, "closed after DISCONNECT");
    watcher.quiet(Duration::from_millis(300)).await;

    // Vanishing (the socket closes without DISCONNECT): the will, at its QoS; retained.
    let (vanishing, _) =
        Raw::connect(port, with_will("vanishing", "will/v", b"offline", 1, true)).await;
    drop(vanishing);
    let p = watcher.publish().await;
    assert_eq!(
        (&*p.topic, &*p.payload, p.qos, p.retain),
        ("will/v", &b"offline"[..], 1, false)
    );
    watcher.send(&Packet::PubAck(p.pid)).await;
    let (mut later, _) = Raw::connect(port, connect("later")).await;
    later.subscribe(1, &[("will/+", 1)]).await;
    let p = later.publish().await;
    assert_eq!(
        (&*p.topic, &*p.payload, p.qos, p.retain),
        ("will/v", &b"offline"[..], 1, true)
    );

    // The daemon's own will through rumqttc: the event loop dropped without a DISCONNECT.
    let mut o = MqttOptions::new("rumqttc-will", "127.0.0.1", port);
    o.set_last_will(rumqttc::LastWill::new(
        "will/r",
        "offline",
        QoS::AtLeastOnce,
        true,
    ));
    let (client, mut eventloop) = AsyncClient::new(o, 10);
    let task = tokio::spawn(async move {
        loop {
            if eventloop.poll().await.is_err() {
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
    });
    client
        .publish("will/r", QoS::AtLeastOnce, true, "online")
        .await
        .expect("queued");
    let p = watcher.publish().await;
    assert_eq!(&*p.payload, b"online");
    watcher.send(&Packet::PubAck(p.pid)).await;
    task.abort();
    let p = watcher.publish().await;
    assert_eq!(
        (&*p.topic, &*p.payload, p.qos),
        ("will/r", &b"offline"[..], 1)
    );
    watcher.send(&Packet::PubAck(p.pid)).await;
}

#[tokio::test]
async fn malformed_and_oversize_packets_close_the_connection_and_publish_the_will() {
    let broker = Broker::start().expect("broker");
    let port = broker.port();
    let (mut watcher, _) = Raw::connect(port, connect("watcher")).await;
    watcher.subscribe(1, &[("will/+", 0)]).await;

    // A reserved packet type after CONNECT.
    let (mut bad, _) = Raw::connect(port, with_will("bad", "will/bad", b"x", 0, false)).await;
    bad.send_bytes(&[0xf0, 0x00]).await;
    assert!(bad.closed_within(T).await, "closed");
    assert_eq!(&*watcher.publish().await.topic, "will/bad");

    // A PUBLISH claiming 256 MiB: closed from the header, nothing allocated for it.
    let (mut big, _) = Raw::connect(port, with_will("big", "will/big", b"x", 0, false)).await;
    big.send_bytes(&[0x30, 0xff, 0xff, 0xff, 0x7f, 0x00]).await;
    assert!(big.closed_within(T).await, "closed");
    assert_eq!(&*watcher.publish().await.topic, "will/big");

    // An invalid topic filter (`#` not last), as mosquitto does.
    let (mut filt, _) = Raw::connect(port, with_will("filt", "will/filt", b"x", 0, false)).await;
    filt.send(&Packet::Subscribe {
        pid: 1,
        filters: vec![("a/#/b".into(), 1)],
    })
    .await;
    assert!(filt.closed_within(T).await, "closed");
    assert_eq!(&*watcher.publish().await.topic, "will/filt");

    // A protocol violation (a second CONNECT), and a packet only a server sends (both publish
    // the will here, as [MQTT-3.1.2-8] says; mosquitto 2.0 closes the first without it and
    // ignores the second).
    let (mut twice, _) = Raw::connect(port, with_will("twice", "will/twice", b"x", 0, false)).await;
    twice.send(&Packet::Connect(connect("twice"))).await;
    assert!(twice.closed_within(T).await, "closed");
    assert_eq!(&*watcher.publish().await.topic, "will/twice");
    let (mut srv, _) = Raw::connect(port, connect("srv")).await;
    srv.send(&Packet::PingResp).await;
    assert!(srv.closed_within(T).await, "closed");

    // Before CONNECT: anything else is closed without an answer; garbage too; MQTT 3.1 gets
    // CONNACK 0x01 (unacceptable protocol version); an empty client id without clean session
    // 0x02 (identifier rejected).
    let mut first = Raw::open(port).await;
    first.send(&Packet::PingReq).await;
    assert_eq!(first.recv(T).await, Recv::Closed);
    let mut garbage = Raw::open(port).await;
    garbage.send_bytes(b"GET / HTTP/1.1\r\n\r\n").await;
    assert_eq!(garbage.recv(T).await, Recv::Closed);
    let mut v31 = Raw::open(port).await;
    let mut b = vec![0x10, 0x00];
    b.extend_from_slice(&[
        0, 6, b'M', b'Q', b'I', b's', b'd', b'p', 3, 2, 0, 30, 0, 1, b'x',
    ]);
    b[1] = (b.len() - 2) as u8;
    v31.send_bytes(&b).await;
    assert_eq!(
        v31.recv(T).await,
        Recv::Packet(Packet::ConnAck {
            session_present: false,
            code: 1
        })
    );
    assert_eq!(v31.recv(T).await, Recv::Closed);
    let mut anon = Raw::open(port).await;
    anon.send(&Packet::Connect(Connect {
        clean_session: false,
        ..connect("")
    }))
    .await;
    assert_eq!(
        anon.recv(T).await,
        Recv::Packet(Packet::ConnAck {
            session_present: false,
            code: 2
        })
    );
    // An empty client id with clean session is given one.
    let (mut anon, present) = Raw::connect(port, connect("")).await;
    assert!(!present);
    anon.send(&Packet::PingReq).await;
    assert_eq!(anon.packet().await, Packet::PingResp);

    // The broker serves on: the watcher still receives.
    watcher.send(&Packet::PingReq).await;
    assert_eq!(watcher.packet().await, Packet::PingResp);
}

#[tokio::test]
async fn a_client_silent_for_one_and_a_half_keep_alives_is_disconnected() {
    let broker = Broker::start().expect("broker");
    let port = broker.port();
    let (mut watcher, _) = Raw::connect(port, connect("watcher")).await;
    watcher.subscribe(1, &[("will/+", 0)]).await;
    let (mut quiet, _) = Raw::connect(
        port,
        Connect {
            keep_alive: 1,
            ..with_will("quiet", "will/quiet", b"x", 0, false)
        },
    )
    .await;
    // Pings keep it alive past 1.5 s.
    let start = Instant::now();
    for _ in 0..4 {
        tokio::time::sleep(Duration::from_millis(700)).await;
        quiet.send(&Packet::PingReq).await;
        assert_eq!(quiet.packet().await, Packet::PingResp);
    }
    // Then silence: closed after 1.5 s, the will published.
    let silent_at = Instant::now();
    assert!(quiet.closed_within(Duration::from_secs(4)).await);
    let after = silent_at.elapsed();
    assert!(
        after >= Duration::from_millis(1400) && after < Duration::from_millis(2500),
        "closed {after:?} after the last ping"
    );
    assert_eq!(&*watcher.publish().await.topic, "will/quiet");
    assert!(start.elapsed() > Duration::from_millis(2800));
}

#[tokio::test]
async fn a_second_connection_with_the_same_client_id_takes_over() {
    let broker = Broker::start().expect("broker");
    let port = broker.port();
    let (mut watcher, _) = Raw::connect(port, connect("watcher")).await;
    watcher.subscribe(1, &[("will/+", 0), ("t", 0)]).await;
    let (mut first, _) = Raw::connect(port, with_will("same", "will/first", b"x", 0, false)).await;
    first.subscribe(1, &[("t", 0)]).await;
    let (mut second, present) = Raw::connect(port, connect("same")).await;
    assert!(!present, "clean session: nothing taken over");
    assert!(first.closed_within(T).await, "the old connection is closed");
    // The old connection's will: it closed without DISCONNECT.
    assert_eq!(&*watcher.publish().await.topic, "will/first");
    // The new one has a fresh (clean) session: no subscription of the old one.
    second.send(&publish("t", 0, 0, false, b"hi")).await;
    assert_eq!(&*watcher.publish().await.payload, b"hi");
    second.quiet(Duration::from_millis(200)).await;
    second.send(&Packet::PingReq).await;
    assert_eq!(second.packet().await, Packet::PingResp);
}

#[tokio::test]
async fn qos2_is_exactly_once_both_ways_including_resent_publishes() {
    let broker = Broker::start().expect("broker");
    let port = broker.port();
    let (mut sub, _) = Raw::connect(port, connect("sub")).await;
    sub.subscribe(1, &[("e/#", 2)]).await;
    let (mut publ, _) = Raw::connect(port, connect("pub")).await;
    let p = publish("e/1", 2, 42, false, b"once");
    publ.send(&p).await;
    assert_eq!(publ.packet().await, Packet::PubRec(42));
    // The publisher did not see the PUBREC and sends again with DUP: not routed again.
    let Packet::Publish(mut again) = p else {
        unreachable!()
    };
    again.dup = true;
    publ.send(&Packet::Publish(again)).await;
    assert_eq!(publ.packet().await, Packet::PubRec(42));
    publ.send(&Packet::PubRel(42)).await;
    assert_eq!(publ.packet().await, Packet::PubComp(42));

    let got = sub.publish().await;
    assert_eq!((got.qos, &*got.payload), (2, &b"once"[..]));
    sub.send(&Packet::PubRec(got.pid)).await;
    assert_eq!(sub.packet().await, Packet::PubRel(got.pid));
    sub.send(&Packet::PubComp(got.pid)).await;
    sub.quiet(Duration::from_millis(300)).await;

    // rumqttc both ways at QoS 2.
    let mut o = Operator::connect(port, "rumqttc-qos2").await;
    o.client
        .subscribe("e/#", QoS::ExactlyOnce)
        .await
        .expect("queued");
    while !matches!(timeout(T, o.rx.recv()).await, Ok(Some(OpMsg::SubAck))) {}
    for i in 0..50 {
        o.client
            .publish("e/r", QoS::ExactlyOnce, false, format!("{i}"))
            .await
            .expect("queued");
    }
    for i in 0..50 {
        assert_eq!(
            o.next_on("e/r", T).await,
            Some((format!("{i}").into_bytes(), false))
        );
    }
    // The raw subscriber gets each once, in order, and completes each handshake.
    let (mut got, mut completed) = (Vec::new(), 0);
    while completed < 50 {
        match sub.packet().await {
            Packet::Publish(p) => {
                assert_eq!((p.qos, p.dup), (2, false));
                got.push(String::from_utf8_lossy(&p.payload).into_owned());
                sub.send(&Packet::PubRec(p.pid)).await;
            }
            Packet::PubRel(pid) => {
                sub.send(&Packet::PubComp(pid)).await;
                completed += 1;
            }
            other => panic!("{other:?}"),
        }
    }
    assert_eq!(got, (0..50).map(|i| i.to_string()).collect::<Vec<_>>());
    sub.quiet(Duration::from_millis(200)).await;
    assert!(o.next_on("e/r", Duration::from_millis(300)).await.is_none());
}

#[tokio::test]
async fn a_persistent_session_keeps_subscriptions_and_resends_what_was_not_acknowledged() {
    let broker = Broker::start().expect("broker");
    let port = broker.port();
    let persistent = Connect {
        clean_session: false,
        ..connect("keeper")
    };
    let (mut k, present) = Raw::connect(port, persistent.clone()).await;
    assert!(!present);
    k.subscribe(1, &[("p/#", 1)]).await;
    let (mut publ, _) = Raw::connect(port, connect("pub")).await;
    publ.send(&publish("p/1", 1, 1, false, b"unacked")).await;
    assert_eq!(publ.packet().await, Packet::PubAck(1));
    let first = k.publish().await;
    assert_eq!(&*first.payload, b"unacked");
    // Gone without acknowledging; meanwhile one QoS 1 and one QoS 0 message.
    k.send(&Packet::Disconnect).await;
    drop(k);
    tokio::time::sleep(Duration::from_millis(100)).await;
    publ.send(&publish("p/2", 1, 2, false, b"while away")).await;
    assert_eq!(publ.packet().await, Packet::PubAck(2));
    publ.send(&publish("p/3", 0, 0, false, b"qos 0, not kept"))
        .await;
    publ.send(&Packet::PingReq).await;
    assert_eq!(publ.packet().await, Packet::PingResp);

    let (mut k, present) = Raw::connect(port, persistent.clone()).await;
    assert!(present, "session present");
    let again = k.publish().await;
    assert_eq!(
        (again.dup, again.pid, &*again.payload),
        (true, first.pid, &b"unacked"[..])
    );
    k.send(&Packet::PubAck(again.pid)).await;
    let queued = k.publish().await;
    assert_eq!((queued.dup, &*queued.payload), (false, &b"while away"[..]));
    k.send(&Packet::PubAck(queued.pid)).await;
    k.quiet(Duration::from_millis(200)).await;
    // Still subscribed.
    publ.send(&publish("p/4", 0, 0, false, b"live")).await;
    assert_eq!(&*k.publish().await.payload, b"live");
    drop(k);
    // Clean session: the stored session is discarded.
    let (mut k, present) = Raw::connect(port, connect("keeper")).await;
    assert!(!present);
    publ.send(&publish("p/5", 0, 0, false, b"not subscribed"))
        .await;
    k.quiet(Duration::from_millis(200)).await;
}

#[tokio::test]
async fn the_inflight_window_waits_for_pubacks_and_a_full_queue_drops_counted() {
    let broker = Broker::start_with(Limits {
        inflight: 2,
        queue_messages: 5,
        ..Limits::default()
    })
    .expect("broker");
    let port = broker.port();
    let (mut sub, _) = Raw::connect(port, connect("slow")).await;
    sub.subscribe(1, &[("f", 1)]).await;
    let (mut publ, _) = Raw::connect(port, connect("pub")).await;
    for i in 1..=10u16 {
        publ.send(&publish("f", 1, i, false, format!("{i}").as_bytes()))
            .await;
        // The publisher is never held up by the slow subscriber.
        assert_eq!(publ.packet().await, Packet::PubAck(i));
    }
    let a = sub.publish().await;
    let b = sub.publish().await;
    sub.quiet(Duration::from_millis(200)).await;
    assert_eq!((&*a.payload, &*b.payload), (&b"1"[..], &b"2"[..]));
    assert_ne!(a.pid, b.pid);
    // 2 in flight, 5 queued, 3 dropped.
    assert_eq!(broker.dropped(), 3);
    // Acknowledging one lets the next one out, in order.
    sub.send(&Packet::PubAck(a.pid)).await;
    assert_eq!(&*sub.publish().await.payload, b"3");
    sub.quiet(Duration::from_millis(200)).await;
    // An unknown PUBACK changes nothing.
    sub.send(&Packet::PubAck(999)).await;
    sub.quiet(Duration::from_millis(200)).await;
    sub.send(&Packet::PubAck(b.pid)).await;
    assert_eq!(&*sub.publish().await.payload, b"4");
}

#[tokio::test]
async fn ten_thousand_qos1_messages_arrive_complete_and_in_order() {
    let broker = Broker::start().expect("broker");
    let port = broker.port();
    let mut sub = Operator::connect(port, "counter").await;
    sub.subscribe("flood/#").await;
    let flooder = Operator::connect(port, "flooder").await;
    const N: usize = 10_000;
    let start = Instant::now();
    for i in 0..N {
        flooder.publish("flood/x", format!("{i}")).await;
    }
    for i in 0..N {
        let (payload, _) = sub
            .next_on("flood/x", Duration::from_secs(10))
            .await
            .unwrap_or_else(|| panic!("message {i} missing"));
        assert_eq!(payload, format!("{i}").into_bytes());
    }
    eprintln!(
        "{N} QoS 1 messages through the test broker in {:?}",
        start.elapsed()
    );
    assert_eq!(broker.dropped(), 0);
}

#[tokio::test]
async fn dropping_the_broker_closes_its_connections() {
    let broker = Broker::start().expect("broker");
    let (mut c, _) = Raw::connect(broker.port(), connect("c")).await;
    drop(broker);
    assert!(c.closed_within(T).await);
}
