//! A small MQTT 3.1.1 broker for the tests: loopback only, in this process, on its own thread
//! (a current-thread tokio runtime), so `cargo test` needs no external broker. It implements
//! what the clients here use (rumqttc in the daemon and in the tests' `Operator`, and the raw
//! clients of `tests/test_broker.rs`), per the OASIS MQTT 3.1.1 standard:
//!
//! - CONNECT/CONNACK: protocol "MQTT" level 4 (another level of "MQTT" or "MQIsdp" gets CONNACK
//!   0x01 and the connection closed, another protocol name is closed at once); any client id
//!   (an empty one is assigned a name with clean session, refused with 0x02 without);
//!   username/password accepted whatever they are; keep-alive: a client silent for 1.5 times
//!   its keep-alive is disconnected; a second connection with the same client id takes the
//!   session over and closes the first (whose last will is published: the standard publishes
//!   it whenever the connection closes without DISCONNECT, as mosquitto does);
//! - clean session 1: the session ends with the connection; clean session 0: subscriptions,
//!   unacknowledged and queued QoS 1/2 messages are kept while the client is away, and on
//!   reconnect the unacknowledged ones are sent again (DUP, same packet ids) and the CONNACK
//!   says session present;
//! - the last will (topic, payload, QoS, retain) published when a connection closes without a
//!   DISCONNECT: EOF or reset, keep-alive expiry, a malformed packet or a protocol violation,
//!   a take-over;
//! - PUBLISH at QoS 0, 1 (PUBACK) and 2 (PUBREC/PUBREL/PUBCOMP, routed on PUBLISH, a resent
//!   PUBLISH with a packet id awaiting PUBREL not routed again), in both directions; outgoing
//!   QoS 1/2 messages get packet ids and wait for their acknowledgements, at most
//!   `Limits::inflight` per session (nothing in odbot or its tests uses QoS 2 but
//!   `tests/test_broker.rs`; it is there so that a QoS 2 client gets the standard's answer);
//! - SUBSCRIBE/SUBACK with `+` and `#` (not matching `$` topics at the first level), granted
//!   QoS = min(requested, 2), an identical filter replacing the subscription; overlapping
//!   subscriptions deliver a message once, at the highest of their QoS ([MQTT-3.3.5-1]; the
//!   standard also allows a copy per subscription); UNSUBSCRIBE/UNSUBACK; PINGREQ/PINGRESP;
//!   DISCONNECT (discards the will);
//! - retained messages: one per topic, an empty retained payload deletes it (and is forwarded
//!   as usual), delivered with retain = 1 after the SUBACK to a new subscription, forwarded
//!   with retain = 0 otherwise;
//! - framing: `decode` and `encode` are pure functions over byte buffers; the remaining length
//!   is limited (`MAX_PACKET_SIZE`, 1 MiB, what the clients here allow): a larger packet is
//!   refused from its header alone and the connection closed, so a connection never buffers
//!   more than one packet plus one read. A malformed packet (bad flags, bad UTF-8, fields past
//!   the remaining length or bytes after them, packet id 0, QoS 3, wildcards in a topic name,
//!   an invalid topic filter, as mosquitto does, a CONNECT that is not first or comes twice,
//!   a packet only a server sends) closes the connection (and publishes the will, as
//!   [MQTT-3.1.2-8] says for any close without DISCONNECT); nothing here panics on what a
//!   client sends.
//!
//! Per-session outgoing queue bound (`Limits`): at most 100,000 messages and 64 MiB of topics
//! and payloads queued behind the in-flight window (100 QoS 1/2 messages sent and not yet
//! acknowledged). A message for a session whose queue is full is dropped for that session,
//! counted (`Broker::dropped`) and reported on stderr: the bound keeps a subscriber that
//! stops reading from growing the test process without limit, and is far above what any test
//! sends (the floods of `tests/mqtt.rs` and `tests/mqtt_daemon.rs` queue at most 10,000
//! commands for the robot), so no test depends on a message being dropped, unlike mosquitto,
//! which drops beyond 1000 queued messages by default. Publishers are never slowed down: a
//! connection's reader does not wait for any other connection, so no pair of clients can
//! deadlock through the broker. The acknowledgements a client does not read are bounded by the
//! same count; past it the client is disconnected.
//!
//! Not implemented (nothing here uses it): TLS, WebSockets, authentication and ACLs, MQTT 5,
//! `$SYS` topics, persistence across broker restarts.

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::fmt;
use std::net::Ipv4Addr;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Notify;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

// ---------------------------------------------------------------------------------------------
// Framing (sans-IO)
// ---------------------------------------------------------------------------------------------

/// The largest remaining length `decode` accepts: 1 MiB, the `max_packet_size` of the clients
/// here (rumqttc compares it with the remaining length too).
pub const MAX_PACKET_SIZE: usize = 1 << 20;

/// The largest remaining length the encoding can express (four bytes of 7 bits).
pub const MAX_REMAINING_LENGTH: usize = 268_435_455;

/// A last will, as CONNECT carries it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Will {
    pub topic: String,
    pub payload: Vec<u8>,
    pub qos: u8,
    pub retain: bool,
}

/// CONNECT; the protocol is always "MQTT" level 4 (`decode` refuses others).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Connect {
    pub clean_session: bool,
    pub keep_alive: u16,
    pub client_id: String,
    pub will: Option<Will>,
    pub username: Option<String>,
    pub password: Option<Vec<u8>>,
}

/// PUBLISH. `pid` is 0 for QoS 0 (no packet identifier on the wire) and non-zero otherwise.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Publish {
    pub dup: bool,
    pub qos: u8,
    pub retain: bool,
    pub topic: Arc<str>,
    pub pid: u16,
    pub payload: Arc<[u8]>,
}

/// An MQTT 3.1.1 control packet, either direction.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Packet {
    Connect(Connect),
    ConnAck {
        session_present: bool,
        code: u8,
    },
    Publish(Publish),
    PubAck(u16),
    PubRec(u16),
    PubRel(u16),
    PubComp(u16),
    /// Topic filters with their requested QoS.
    Subscribe {
        pid: u16,
        filters: Vec<(String, u8)>,
    },
    /// One return code per filter: the granted QoS, or 0x80 for a failure.
    SubAck {
        pid: u16,
        codes: Vec<u8>,
    },
    Unsubscribe {
        pid: u16,
        filters: Vec<String>,
    },
    UnsubAck(u16),
    PingReq,
    PingResp,
    Disconnect,
}

/// Why bytes are not a valid packet. Every error means: close the connection.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Error {
    /// The remaining length exceeds the limit; the packet body was not looked at.
    TooLarge {
        len: usize,
        max: usize,
    },
    /// A CONNECT of MQTT ("MQTT" or "MQIsdp") at a level other than 4: answer CONNACK 0x01.
    UnsupportedProtocolLevel(u8),
    Malformed(&'static str),
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::TooLarge { len, max } => {
                write!(f, "remaining length {len} exceeds the limit of {max} bytes")
            }
            Error::UnsupportedProtocolLevel(l) => write!(f, "unsupported protocol level {l}"),
            Error::Malformed(why) => write!(f, "malformed packet: {why}"),
        }
    }
}

impl std::error::Error for Error {}

/// The first complete packet in `buf` and the number of bytes it takes; `Ok(None)` when `buf`
/// holds only part of one. Remaining length limited to `MAX_PACKET_SIZE`.
pub fn decode(buf: &[u8]) -> Result<Option<(Packet, usize)>, Error> {
    decode_limited(buf, MAX_PACKET_SIZE)
}

/// `decode` with another limit on the remaining length (at most `MAX_REMAINING_LENGTH`).
pub fn decode_limited(buf: &[u8], max: usize) -> Result<Option<(Packet, usize)>, Error> {
    let Some(&first) = buf.first() else {
        return Ok(None);
    };
    let (kind, flags) = (first >> 4, first & 0x0f);
    let flags_ok = match kind {
        3 => true, // PUBLISH: DUP, QoS, RETAIN, checked below
        6 | 8 | 10 => flags == 0b0010,
        1 | 2 | 4 | 5 | 7 | 9 | 11 | 12 | 13 | 14 => flags == 0,
        _ => return Err(Error::Malformed("reserved packet type")),
    };
    if !flags_ok {
        return Err(Error::Malformed("reserved fixed-header flags"));
    }
    let mut len = 0usize;
    let mut header = 1;
    loop {
        if header > 4 {
            return Err(Error::Malformed("remaining length longer than 4 bytes"));
        }
        let Some(&b) = buf.get(header) else {
            return Ok(None);
        };
        len |= usize::from(b & 0x7f) << (7 * (header - 1));
        header += 1;
        if b & 0x80 == 0 {
            break;
        }
    }
    if len > max {
        return Err(Error::TooLarge { len, max });
    }
    let Some(body) = buf.get(header..header + len) else {
        return Ok(None);
    };
    let mut c = Cursor { b: body };
    let packet = match kind {
        1 => Packet::Connect(decode_connect(&mut c)?),
        2 => {
            let ack_flags = c.u8()?;
            if ack_flags & 0xfe != 0 {
                return Err(Error::Malformed("reserved CONNACK flags"));
            }
            Packet::ConnAck {
                session_present: ack_flags & 1 == 1,
                code: c.u8()?,
            }
        }
        3 => {
            let qos = (flags >> 1) & 0b11;
            let dup = flags & 0b1000 != 0;
            if qos == 3 {
                return Err(Error::Malformed("PUBLISH with QoS 3"));
            }
            if dup && qos == 0 {
                return Err(Error::Malformed("DUP set on a QoS 0 PUBLISH"));
            }
            let topic = c.string()?;
            if !valid_topic_name(topic) {
                return Err(Error::Malformed("PUBLISH topic empty or with a wildcard"));
            }
            let topic: Arc<str> = topic.into();
            let pid = if qos > 0 { c.pid()? } else { 0 };
            Packet::Publish(Publish {
                dup,
                qos,
                retain: flags & 1 == 1,
                topic,
                pid,
                payload: c.rest().into(),
            })
        }
        4 => Packet::PubAck(c.pid()?),
        5 => Packet::PubRec(c.pid()?),
        6 => Packet::PubRel(c.pid()?),
        7 => Packet::PubComp(c.pid()?),
        8 => {
            let pid = c.pid()?;
            let mut filters = Vec::new();
            while !c.b.is_empty() {
                let filter = c.filter()?;
                let qos = c.u8()?;
                if qos > 2 {
                    return Err(Error::Malformed("SUBSCRIBE QoS byte above 2"));
                }
                filters.push((filter, qos));
            }
            if filters.is_empty() {
                return Err(Error::Malformed("SUBSCRIBE without a topic filter"));
            }
            Packet::Subscribe { pid, filters }
        }
        9 => {
            let pid = c.pid()?;
            let codes = c.rest().to_vec();
            if codes.is_empty() || codes.iter().any(|&r| r > 2 && r != 0x80) {
                return Err(Error::Malformed("SUBACK return codes"));
            }
            Packet::SubAck { pid, codes }
        }
        10 => {
            let pid = c.pid()?;
            let mut filters = Vec::new();
            while !c.b.is_empty() {
                filters.push(c.filter()?);
            }
            if filters.is_empty() {
                return Err(Error::Malformed("UNSUBSCRIBE without a topic filter"));
            }
            Packet::Unsubscribe { pid, filters }
        }
        11 => Packet::UnsubAck(c.pid()?),
        12 => Packet::PingReq,
        13 => Packet::PingResp,
        _ => Packet::Disconnect, // 14; 0 and 15 returned above
    };
    c.end()?;
    Ok(Some((packet, header + len)))
}

fn decode_connect(c: &mut Cursor<'_>) -> Result<Connect, Error> {
    let name = c.string()?;
    let level = c.u8()?;
    match (name, level) {
        ("MQTT", 4) => {}
        ("MQTT" | "MQIsdp", l) => return Err(Error::UnsupportedProtocolLevel(l)),
        _ => return Err(Error::Malformed("CONNECT of an unknown protocol")),
    }
    let flags = c.u8()?;
    if flags & 1 != 0 {
        return Err(Error::Malformed("reserved CONNECT flag set"));
    }
    let will_flag = flags & 0b100 != 0;
    let will_qos = (flags >> 3) & 0b11;
    let will_retain = flags & 0b10_0000 != 0;
    let password_flag = flags & 0b100_0000 != 0;
    let username_flag = flags & 0b1000_0000 != 0;
    if !will_flag && (will_qos != 0 || will_retain) {
        return Err(Error::Malformed("will QoS or retain without a will"));
    }
    if will_qos == 3 {
        return Err(Error::Malformed("will QoS 3"));
    }
    if password_flag && !username_flag {
        return Err(Error::Malformed("password without a user name"));
    }
    let keep_alive = c.u16()?;
    let client_id = c.string()?.to_string();
    let will = if will_flag {
        let topic = c.string()?;
        if !valid_topic_name(topic) {
            return Err(Error::Malformed("will topic empty or with a wildcard"));
        }
        Some(Will {
            topic: topic.to_string(),
            payload: c.bytes()?.to_vec(),
            qos: will_qos,
            retain: will_retain,
        })
    } else {
        None
    };
    let username = if username_flag {
        Some(c.string()?.to_string())
    } else {
        None
    };
    let password = if password_flag {
        Some(c.bytes()?.to_vec())
    } else {
        None
    };
    Ok(Connect {
        clean_session: flags & 0b10 != 0,
        keep_alive,
        client_id,
        will,
        username,
        password,
    })
}

/// Reads the fields of one packet body; every read is bounds-checked.
struct Cursor<'a> {
    b: &'a [u8],
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], Error> {
        if self.b.len() < n {
            return Err(Error::Malformed("a field runs past the remaining length"));
        }
        let (head, rest) = self.b.split_at(n);
        self.b = rest;
        Ok(head)
    }

    fn u8(&mut self) -> Result<u8, Error> {
        Ok(self.take(1)?[0])
    }

    fn u16(&mut self) -> Result<u16, Error> {
        let b = self.take(2)?;
        Ok(u16::from_be_bytes([b[0], b[1]]))
    }

    fn pid(&mut self) -> Result<u16, Error> {
        match self.u16()? {
            0 => Err(Error::Malformed("packet identifier 0")),
            p => Ok(p),
        }
    }

    fn bytes(&mut self) -> Result<&'a [u8], Error> {
        let n = usize::from(self.u16()?);
        self.take(n)
    }

    fn string(&mut self) -> Result<&'a str, Error> {
        let s =
            std::str::from_utf8(self.bytes()?).map_err(|_| Error::Malformed("string not UTF-8"))?;
        if s.contains('\0') {
            return Err(Error::Malformed("U+0000 in a string"));
        }
        Ok(s)
    }

    fn filter(&mut self) -> Result<String, Error> {
        let f = self.string()?;
        if !valid_topic_filter(f) {
            return Err(Error::Malformed("invalid topic filter"));
        }
        Ok(f.to_string())
    }

    fn rest(&mut self) -> &'a [u8] {
        std::mem::take(&mut self.b)
    }

    fn end(self) -> Result<(), Error> {
        if self.b.is_empty() {
            Ok(())
        } else {
            Err(Error::Malformed("bytes after the packet's fields"))
        }
    }
}

/// Appends the variable-length encoding of a remaining length.
pub fn encode_remaining_length(mut len: usize, out: &mut Vec<u8>) {
    assert!(
        len <= MAX_REMAINING_LENGTH,
        "remaining length {len} too large"
    );
    loop {
        let mut b = (len % 128) as u8;
        len /= 128;
        if len > 0 {
            b |= 0x80;
        }
        out.push(b);
        if len == 0 {
            return;
        }
    }
}

fn put_u16(out: &mut Vec<u8>, v: u16) {
    out.extend_from_slice(&v.to_be_bytes());
}

fn put_bytes(out: &mut Vec<u8>, b: &[u8]) {
    let n = u16::try_from(b.len()).expect("an MQTT string or binary field is at most 65535 bytes");
    put_u16(out, n);
    out.extend_from_slice(b);
}

/// Appends the encoding of `p` to `out`. Panics only on what cannot be encoded (a string
/// longer than 65535 bytes, a remaining length above `MAX_REMAINING_LENGTH`), which the broker
/// never builds: it only forwards what `decode` accepted.
pub fn encode(p: &Packet, out: &mut Vec<u8>) {
    let str_len = |s: &[u8]| 2 + s.len();
    let (first, len) = match p {
        Packet::Connect(c) => {
            let mut n = str_len(b"MQTT") + 1 + 1 + 2 + str_len(c.client_id.as_bytes());
            if let Some(w) = &c.will {
                n += str_len(w.topic.as_bytes()) + str_len(&w.payload);
            }
            n += c.username.as_ref().map_or(0, |u| str_len(u.as_bytes()));
            n += c.password.as_ref().map_or(0, |p| str_len(p));
            (0x10, n)
        }
        Packet::ConnAck { .. } => (0x20, 2),
        Packet::Publish(p) => {
            let flags = u8::from(p.dup) << 3 | p.qos << 1 | u8::from(p.retain);
            let pid = if p.qos > 0 { 2 } else { 0 };
            (
                0x30 | flags,
                str_len(p.topic.as_bytes()) + pid + p.payload.len(),
            )
        }
        Packet::PubAck(_) => (0x40, 2),
        Packet::PubRec(_) => (0x50, 2),
        Packet::PubRel(_) => (0x62, 2),
        Packet::PubComp(_) => (0x70, 2),
        Packet::Subscribe { filters, .. } => (
            0x82,
            2 + filters
                .iter()
                .map(|(f, _)| str_len(f.as_bytes()) + 1)
                .sum::<usize>(),
        ),
        Packet::SubAck { codes, .. } => (0x90, 2 + codes.len()),
        Packet::Unsubscribe { filters, .. } => (
            0xa2,
            2 + filters.iter().map(|f| str_len(f.as_bytes())).sum::<usize>(),
        ),
        Packet::UnsubAck(_) => (0xb0, 2),
        Packet::PingReq => (0xc0, 0),
        Packet::PingResp => (0xd0, 0),
        Packet::Disconnect => (0xe0, 0),
    };
    out.push(first);
    encode_remaining_length(len, out);
    let body_start = out.len();
    match p {
        Packet::Connect(c) => {
            put_bytes(out, b"MQTT");
            out.push(4);
            let mut flags = u8::from(c.clean_session) << 1;
            if let Some(w) = &c.will {
                flags |= 0b100 | w.qos << 3 | u8::from(w.retain) << 5;
            }
            flags |= u8::from(c.password.is_some()) << 6 | u8::from(c.username.is_some()) << 7;
            out.push(flags);
            put_u16(out, c.keep_alive);
            put_bytes(out, c.client_id.as_bytes());
            if let Some(w) = &c.will {
                put_bytes(out, w.topic.as_bytes());
                put_bytes(out, &w.payload);
            }
            if let Some(u) = &c.username {
                put_bytes(out, u.as_bytes());
            }
            if let Some(p) = &c.password {
                put_bytes(out, p);
            }
        }
        Packet::ConnAck {
            session_present,
            code,
        } => out.extend_from_slice(&[u8::from(*session_present), *code]),
        Packet::Publish(p) => {
            put_bytes(out, p.topic.as_bytes());
            if p.qos > 0 {
                put_u16(out, p.pid);
            }
            out.extend_from_slice(&p.payload);
        }
        Packet::PubAck(pid)
        | Packet::PubRec(pid)
        | Packet::PubRel(pid)
        | Packet::PubComp(pid)
        | Packet::UnsubAck(pid) => put_u16(out, *pid),
        Packet::Subscribe { pid, filters } => {
            put_u16(out, *pid);
            for (f, q) in filters {
                put_bytes(out, f.as_bytes());
                out.push(*q);
            }
        }
        Packet::SubAck { pid, codes } => {
            put_u16(out, *pid);
            out.extend_from_slice(codes);
        }
        Packet::Unsubscribe { pid, filters } => {
            put_u16(out, *pid);
            for f in filters {
                put_bytes(out, f.as_bytes());
            }
        }
        Packet::PingReq | Packet::PingResp | Packet::Disconnect => {}
    }
    debug_assert_eq!(out.len() - body_start, len, "remaining length of {p:?}");
}

/// A topic name a PUBLISH (or a will) may carry: not empty, no wildcard.
pub fn valid_topic_name(t: &str) -> bool {
    !t.is_empty() && !t.contains(['+', '#'])
}

/// A topic filter a SUBSCRIBE may carry: not empty, `+` only as a whole level, `#` only as
/// the whole last level.
pub fn valid_topic_filter(f: &str) -> bool {
    if f.is_empty() {
        return false;
    }
    let levels: Vec<&str> = f.split('/').collect();
    levels.iter().enumerate().all(|(i, l)| {
        (!l.contains('+') || *l == "+")
            && (!l.contains('#') || (*l == "#" && i == levels.len() - 1))
    })
}

/// Whether a (valid) topic filter matches a topic name. `#` also matches the parent level
/// (`a/#` matches `a`); a filter starting with a wildcard does not match a topic starting
/// with `$`.
pub fn topic_matches(filter: &str, topic: &str) -> bool {
    if topic.starts_with('$') && filter.starts_with(['+', '#']) {
        return false;
    }
    let (mut f, mut t) = (filter.split('/'), topic.split('/'));
    loop {
        match (f.next(), t.next()) {
            (Some("#"), _) => return true,
            (None, None) => return true,
            (Some("+"), Some(_)) => {}
            (Some(a), Some(b)) if a == b => {}
            _ => return false,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The broker
// ---------------------------------------------------------------------------------------------

/// Bounds of one broker (see the module documentation).
#[derive(Debug, Clone)]
pub struct Limits {
    /// Largest remaining length accepted from a client.
    pub max_packet_size: usize,
    /// QoS 1/2 messages sent to a session and not yet acknowledged (at most 65535).
    pub inflight: usize,
    /// Messages queued for a session behind its in-flight window; also the bound on the
    /// acknowledgements waiting to be written to a client.
    pub queue_messages: usize,
    /// Bytes (topics and payloads) queued for a session behind its in-flight window.
    pub queue_bytes: usize,
    /// How long a new connection may take to send its CONNECT.
    pub connect_timeout: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_packet_size: MAX_PACKET_SIZE,
            inflight: 100,
            queue_messages: 100_000,
            queue_bytes: 64 << 20,
            connect_timeout: Duration::from_secs(10),
        }
    }
}

/// A running broker on 127.0.0.1. Dropping it stops it and closes every connection (their
/// wills are not published); `detach` leaves it running until the process exits.
pub struct Broker {
    port: u16,
    shared: Arc<Shared>,
    shutdown: CancellationToken,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Broker {
    /// Starts a broker with the default limits on 127.0.0.1, on a port the OS picks.
    pub fn start() -> std::io::Result<Broker> {
        Broker::start_with(Limits::default())
    }

    /// Starts a broker with the given limits. The socket is bound and listening when this
    /// returns (port 0: no race for a free port); connections are served on a thread of
    /// the broker's own.
    pub fn start_with(limits: Limits) -> std::io::Result<Broker> {
        Broker::start_on(0, limits)
    }

    /// Starts a broker on 127.0.0.1:`port` (0: a port the OS picks). A test that stops a
    /// broker (drops it) and starts another on the same port has a broker restart, with the
    /// retained messages gone, as after a mosquitto restart without persistence.
    pub fn start_on(port: u16, mut limits: Limits) -> std::io::Result<Broker> {
        limits.inflight = limits.inflight.clamp(1, 65_535);
        limits.max_packet_size = limits.max_packet_size.min(MAX_REMAINING_LENGTH);
        let listener = std::net::TcpListener::bind((Ipv4Addr::LOCALHOST, port))?;
        listener.set_nonblocking(true)?;
        let port = listener.local_addr()?.port();
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?;
        let shared = Arc::new(Shared {
            limits,
            state: Mutex::new(State::default()),
        });
        let shutdown = CancellationToken::new();
        let (shared2, shutdown2) = (shared.clone(), shutdown.clone());
        let thread = std::thread::Builder::new()
            .name(format!("test-broker-{port}"))
            .spawn(move || {
                runtime.block_on(accept_loop(listener, shared2, shutdown2));
                // Dropping the runtime drops every connection task: their sockets close.
                drop(runtime);
            })?;
        Ok(Broker {
            port,
            shared,
            shutdown,
            thread: Some(thread),
        })
    }

    pub fn port(&self) -> u16 {
        self.port
    }

    /// Messages dropped so far because a session's queue was full.
    pub fn dropped(&self) -> u64 {
        self.shared.lock().dropped
    }

    /// Last wills published so far: a client that said DISCONNECT before closing never adds
    /// one, so a test can tell a clean exit's `offline` from the will's identical payload.
    pub fn wills_published(&self) -> u64 {
        self.shared.lock().wills_published
    }

    /// Whether a connection currently serves the session of `client_id`.
    pub fn connected(&self, client_id: &str) -> bool {
        self.shared
            .lock()
            .sessions
            .get(client_id)
            .is_some_and(|s| s.conn.is_some())
    }

    /// Leaves the broker running until the process exits; returns its port.
    pub fn detach(mut self) -> u16 {
        self.thread = None;
        self.port
    }
}

impl Drop for Broker {
    fn drop(&mut self) {
        if let Some(t) = self.thread.take() {
            self.shutdown.cancel();
            let _ = t.join();
        }
    }
}

struct Shared {
    limits: Limits,
    state: Mutex<State>,
}

#[derive(Default)]
struct State {
    sessions: HashMap<String, Session>,
    retained: BTreeMap<String, Delivery>,
    next_conn: u64,
    next_auto_id: u64,
    dropped: u64,
    /// Last wills published so far (connections that ended without DISCONNECT).
    wills_published: u64,
}

/// A message on its way to one session (or, in `State::retained`, the retained message of a
/// topic with the QoS it was published at).
#[derive(Clone)]
struct Delivery {
    topic: Arc<str>,
    payload: Arc<[u8]>,
    qos: u8,
    retain: bool,
}

impl Delivery {
    fn bytes(&self) -> usize {
        self.topic.len() + self.payload.len()
    }

    fn publish(&self, pid: u16, dup: bool) -> Packet {
        Packet::Publish(Publish {
            dup,
            qos: self.qos,
            retain: self.retain,
            topic: self.topic.clone(),
            pid,
            payload: self.payload.clone(),
        })
    }
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Stage {
    /// QoS 1 sent, waiting for PUBACK.
    Qos1Sent,
    /// QoS 2 sent, waiting for PUBREC.
    Qos2Sent,
    /// PUBREL sent, waiting for PUBCOMP.
    Released,
}

struct Inflight {
    pid: u16,
    msg: Delivery,
    stage: Stage,
}

/// The connection currently serving a session.
struct Conn {
    id: u64,
    kill: CancellationToken,
    wake: Arc<Notify>,
    will: Option<Will>,
}

struct Session {
    clean: bool,
    /// Topic filters and granted QoS, in subscription order.
    subs: Vec<(String, u8)>,
    conn: Option<Conn>,
    /// Packets for the current connection that are not subject to the in-flight window
    /// (CONNACK, acknowledgements, resent messages), in order.
    control: VecDeque<Packet>,
    /// Messages waiting for the in-flight window, in order.
    queue: VecDeque<Delivery>,
    queued_bytes: usize,
    /// Sent QoS 1/2 messages not yet acknowledged, in the order they were sent.
    inflight: VecDeque<Inflight>,
    last_pid: u16,
    /// Packet ids of incoming QoS 2 messages routed and waiting for their PUBREL.
    awaiting_rel: HashSet<u16>,
    dropped: u64,
}

impl Session {
    fn new(clean: bool) -> Session {
        Session {
            clean,
            subs: Vec::new(),
            conn: None,
            control: VecDeque::new(),
            queue: VecDeque::new(),
            queued_bytes: 0,
            inflight: VecDeque::new(),
            last_pid: 0,
            awaiting_rel: HashSet::new(),
            dropped: 0,
        }
    }

    fn served_by(&self, conn: u64) -> bool {
        self.conn.as_ref().is_some_and(|c| c.id == conn)
    }

    fn wake(&self) {
        if let Some(c) = &self.conn {
            c.wake.notify_one();
        }
    }

    /// Queues a message; false (and the message dropped) when the queue is full.
    fn enqueue(&mut self, id: &str, limits: &Limits, d: Delivery) -> bool {
        if self.queue.len() >= limits.queue_messages
            || self.queued_bytes + d.bytes() > limits.queue_bytes
        {
            self.dropped += 1;
            if self.dropped == 1 || self.dropped.is_multiple_of(1000) {
                eprintln!(
                    "test broker: the queue of client {id:?} is full ({} messages, {} bytes); \
                     dropped {} messages for it so far (the latest on {})",
                    self.queue.len(),
                    self.queued_bytes,
                    self.dropped,
                    d.topic
                );
            }
            return false;
        }
        self.queued_bytes += d.bytes();
        self.queue.push_back(d);
        self.wake();
        true
    }

    fn next_pid(&mut self) -> u16 {
        loop {
            self.last_pid = self.last_pid.checked_add(1).unwrap_or(1);
            let pid = self.last_pid;
            if !self.inflight.iter().any(|f| f.pid == pid) {
                return pid;
            }
        }
    }
}

impl State {
    /// Stores or deletes the retained message, and queues the message for every session with
    /// a matching subscription (once, at the highest granted QoS, QoS 0 not for an absent
    /// session).
    fn route(
        &mut self,
        limits: &Limits,
        topic: Arc<str>,
        payload: Arc<[u8]>,
        qos: u8,
        retain: bool,
    ) {
        if retain {
            if payload.is_empty() {
                self.retained.remove(&*topic);
            } else {
                let kept = Delivery {
                    topic: topic.clone(),
                    payload: payload.clone(),
                    qos,
                    retain: true,
                };
                self.retained.insert(topic.to_string(), kept);
            }
        }
        for (id, s) in self.sessions.iter_mut() {
            let granted = s
                .subs
                .iter()
                .filter(|(f, _)| topic_matches(f, &topic))
                .map(|&(_, q)| q)
                .max();
            let Some(granted) = granted else { continue };
            let qos = qos.min(granted);
            if s.conn.is_none() && qos == 0 {
                continue;
            }
            let d = Delivery {
                topic: topic.clone(),
                payload: payload.clone(),
                qos,
                retain: false,
            };
            if !s.enqueue(id, limits, d) {
                self.dropped += 1;
            }
        }
    }

    fn publish_will(&mut self, limits: &Limits, w: Will) {
        self.wills_published += 1;
        self.route(limits, w.topic.into(), w.payload.into(), w.qos, w.retain);
    }
}

/// What a packet from a connected client leads to.
enum Step {
    Continue,
    Disconnect,
    Close(&'static str),
}

/// How a connection ended.
enum End {
    /// DISCONNECT: the will is discarded.
    Disconnect,
    /// Another connection took the session (already handled at its CONNECT).
    TakenOver,
    /// EOF, reset or a write error.
    Closed,
    /// Closed by the broker: keep-alive, malformed packet, protocol violation.
    Violation(String),
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic elsewhere while holding the lock leaves consistent-enough state for a test.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Takes a session for a new connection (after an accepted CONNECT); queues its CONNACK
    /// and, for a resumed session, the unacknowledged messages.
    fn register(&self, c: Connect, conn: &Conn) -> String {
        let mut guard = self.lock();
        let st = &mut *guard;
        let id = if c.client_id.is_empty() {
            st.next_auto_id += 1;
            format!("test-broker-auto-{}", st.next_auto_id)
        } else {
            c.client_id
        };
        let mut old_will = None;
        if let Some(old) = st.sessions.get_mut(&id) {
            if let Some(oc) = old.conn.take() {
                oc.kill.cancel();
                old_will = oc.will;
            }
            old.control.clear();
            if c.clean_session || old.clean {
                st.sessions.remove(&id);
            }
        }
        let present = st.sessions.contains_key(&id);
        let s = st
            .sessions
            .entry(id.clone())
            .or_insert_with(|| Session::new(c.clean_session));
        s.conn = Some(Conn {
            id: conn.id,
            kill: conn.kill.clone(),
            wake: conn.wake.clone(),
            will: c.will,
        });
        s.control.push_back(Packet::ConnAck {
            session_present: present,
            code: 0,
        });
        for f in &s.inflight {
            s.control.push_back(match f.stage {
                Stage::Qos1Sent | Stage::Qos2Sent => f.msg.publish(f.pid, true),
                Stage::Released => Packet::PubRel(f.pid),
            });
        }
        s.wake();
        if let Some(w) = old_will {
            st.publish_will(&self.limits, w);
        }
        id
    }

    /// Handles one packet from the connection `conn` of session `id`.
    fn handle(&self, id: &str, conn: u64, p: Packet) -> Step {
        let limits = &self.limits;
        let mut guard = self.lock();
        let st = &mut *guard;
        let State {
            sessions,
            retained,
            dropped,
            ..
        } = &mut *st;
        let Some(s) = sessions.get_mut(id).filter(|s| s.served_by(conn)) else {
            return Step::Close("session taken over");
        };
        let mut to_route = None;
        let step = match p {
            Packet::Publish(p) => {
                match p.qos {
                    0 => to_route = Some(p),
                    1 => {
                        s.control.push_back(Packet::PubAck(p.pid));
                        to_route = Some(p);
                    }
                    _ => {
                        s.control.push_back(Packet::PubRec(p.pid));
                        if s.awaiting_rel.insert(p.pid) {
                            to_route = Some(p);
                        }
                    }
                }
                Step::Continue
            }
            Packet::PubAck(pid) => {
                if let Some(i) = s
                    .inflight
                    .iter()
                    .position(|f| f.pid == pid && f.stage == Stage::Qos1Sent)
                {
                    s.inflight.remove(i);
                }
                Step::Continue
            }
            Packet::PubRec(pid) => {
                if let Some(f) = s
                    .inflight
                    .iter_mut()
                    .find(|f| f.pid == pid && f.stage != Stage::Qos1Sent)
                {
                    f.stage = Stage::Released;
                    s.control.push_back(Packet::PubRel(pid));
                }
                Step::Continue
            }
            Packet::PubComp(pid) => {
                if let Some(i) = s
                    .inflight
                    .iter()
                    .position(|f| f.pid == pid && f.stage == Stage::Released)
                {
                    s.inflight.remove(i);
                }
                Step::Continue
            }
            Packet::PubRel(pid) => {
                s.awaiting_rel.remove(&pid);
                s.control.push_back(Packet::PubComp(pid));
                Step::Continue
            }
            Packet::Subscribe { pid, filters } => {
                let mut codes = Vec::with_capacity(filters.len());
                let mut deliveries = Vec::new();
                for (filter, qos) in filters {
                    let granted = qos.min(2);
                    for r in retained.values() {
                        if topic_matches(&filter, &r.topic) {
                            let mut d = r.clone();
                            d.qos = d.qos.min(granted);
                            deliveries.push(d);
                        }
                    }
                    match s.subs.iter_mut().find(|(f, _)| *f == filter) {
                        Some(existing) => existing.1 = granted,
                        None => s.subs.push((filter, granted)),
                    }
                    codes.push(granted);
                }
                // The SUBACK goes out before the retained messages: `control` is written
                // before `queue`.
                s.control.push_back(Packet::SubAck { pid, codes });
                for d in deliveries {
                    if !s.enqueue(id, limits, d) {
                        *dropped += 1;
                    }
                }
                Step::Continue
            }
            Packet::Unsubscribe { pid, filters } => {
                s.subs.retain(|(f, _)| !filters.contains(f));
                s.control.push_back(Packet::UnsubAck(pid));
                Step::Continue
            }
            Packet::PingReq => {
                s.control.push_back(Packet::PingResp);
                Step::Continue
            }
            Packet::Disconnect => {
                if let Some(c) = s.conn.as_mut() {
                    c.will = None;
                }
                Step::Disconnect
            }
            Packet::Connect(_) => Step::Close("a second CONNECT"),
            Packet::ConnAck { .. }
            | Packet::SubAck { .. }
            | Packet::UnsubAck(_)
            | Packet::PingResp => Step::Close("a packet only a server sends"),
        };
        let step = if s.control.len() > limits.queue_messages {
            Step::Close("the client does not read its acknowledgements")
        } else {
            step
        };
        s.wake();
        if let Some(p) = to_route {
            st.route(limits, p.topic, p.payload, p.qos, p.retain);
        }
        step
    }

    /// Encodes what the connection `conn` of session `id` may send now into `out` (about
    /// 64 KiB at most); false when the session has been taken over.
    fn fill(&self, id: &str, conn: u64, out: &mut Vec<u8>) -> bool {
        const BATCH: usize = 64 << 10;
        let mut guard = self.lock();
        let Some(s) = guard.sessions.get_mut(id).filter(|s| s.served_by(conn)) else {
            return false;
        };
        while out.len() < BATCH {
            let Some(p) = s.control.pop_front() else {
                break;
            };
            encode(&p, out);
        }
        while out.len() < BATCH {
            let Some(front) = s.queue.front() else { break };
            if front.qos > 0 && s.inflight.len() >= self.limits.inflight {
                break;
            }
            let Some(d) = s.queue.pop_front() else { break };
            s.queued_bytes -= d.bytes();
            if d.qos == 0 {
                encode(&d.publish(0, false), out);
            } else {
                let pid = s.next_pid();
                encode(&d.publish(pid, false), out);
                let stage = if d.qos == 1 {
                    Stage::Qos1Sent
                } else {
                    Stage::Qos2Sent
                };
                s.inflight.push_back(Inflight { pid, msg: d, stage });
            }
        }
        true
    }

    /// The connection `conn` of session `id` has ended: publishes its will unless it sent
    /// DISCONNECT, ends a clean session.
    fn close(&self, id: &str, conn: u64) {
        let mut guard = self.lock();
        let st = &mut *guard;
        let Some(s) = st.sessions.get_mut(id).filter(|s| s.served_by(conn)) else {
            return; // taken over: the new connection's CONNECT dealt with this one
        };
        let will = s.conn.take().and_then(|c| c.will);
        s.control.clear();
        if s.clean {
            st.sessions.remove(id);
        }
        if let Some(w) = will {
            st.publish_will(&self.limits, w);
        }
    }
}

async fn accept_loop(
    listener: std::net::TcpListener,
    shared: Arc<Shared>,
    shutdown: CancellationToken,
) {
    let listener = match TcpListener::from_std(listener) {
        Ok(l) => l,
        Err(e) => {
            eprintln!("test broker: cannot use the listening socket: {e}");
            return;
        }
    };
    loop {
        tokio::select! {
            _ = shutdown.cancelled() => return,
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => {
                    tokio::spawn(connection(shared.clone(), stream));
                }
                Err(e) => {
                    eprintln!("test broker: accept: {e}");
                    tokio::time::sleep(Duration::from_millis(10)).await;
                }
            },
        }
    }
}

/// How much one socket read takes at most.
const READ_CHUNK: usize = 16 << 10;

/// Reads until `buf` starts with a complete packet; returns it and removes it from `buf`.
async fn read_packet(
    rd: &mut OwnedReadHalf,
    buf: &mut Vec<u8>,
    max: usize,
) -> Result<Packet, Option<Error>> {
    let mut chunk = vec![0u8; READ_CHUNK];
    loop {
        if let Some((p, n)) = decode_limited(buf, max).map_err(Some)? {
            buf.drain(..n);
            return Ok(p);
        }
        match rd.read(&mut chunk).await {
            Ok(0) | Err(_) => return Err(None),
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
        }
    }
}

/// Writes a refusing CONNACK and closes.
async fn refuse(mut wr: OwnedWriteHalf, code: u8) {
    let mut out = Vec::new();
    encode(
        &Packet::ConnAck {
            session_present: false,
            code,
        },
        &mut out,
    );
    let _ = wr.write_all(&out).await;
    let _ = wr.shutdown().await;
}

async fn connection(shared: Arc<Shared>, stream: TcpStream) {
    let _ = stream.set_nodelay(true);
    let (mut rd, wr) = stream.into_split();
    let mut buf = Vec::new();
    let max = shared.limits.max_packet_size;
    let first = tokio::time::timeout(
        shared.limits.connect_timeout,
        read_packet(&mut rd, &mut buf, max),
    )
    .await;
    let connect = match first {
        Ok(Ok(Packet::Connect(c))) => c,
        Ok(Err(Some(Error::UnsupportedProtocolLevel(_)))) => return refuse(wr, 0x01).await,
        Ok(Err(Some(e))) => {
            eprintln!("test broker: closing a new connection: {e}");
            return;
        }
        Ok(Ok(p)) => {
            eprintln!("test broker: closing a connection whose first packet is {p:?}, not CONNECT");
            return;
        }
        Ok(Err(None)) => return, // closed before CONNECT
        Err(_) => {
            eprintln!(
                "test broker: no CONNECT within {:?}",
                shared.limits.connect_timeout
            );
            return;
        }
    };
    if connect.client_id.is_empty() && !connect.clean_session {
        return refuse(wr, 0x02).await;
    }
    let keep_alive = connect.keep_alive;
    let conn = {
        let mut st = shared.lock();
        st.next_conn += 1;
        Conn {
            id: st.next_conn,
            kill: CancellationToken::new(),
            wake: Arc::new(Notify::new()),
            will: None,
        }
    };
    let id = shared.register(connect, &conn);
    let mut wr = wr;
    let end = tokio::select! {
        end = read_loop(&shared, &mut rd, buf, &id, conn.id, keep_alive) => end,
        end = write_loop(&shared, &mut wr, &id, conn.id, &conn.wake) => end,
        _ = conn.kill.cancelled() => End::TakenOver,
    };
    match &end {
        End::Violation(why) => eprintln!("test broker: closing the connection of {id:?}: {why}"),
        End::TakenOver => {
            eprintln!("test broker: {id:?} connected again; closing its old connection")
        }
        End::Disconnect | End::Closed => {}
    }
    shared.close(&id, conn.id);
}

async fn read_loop(
    shared: &Shared,
    rd: &mut OwnedReadHalf,
    mut buf: Vec<u8>,
    id: &str,
    conn: u64,
    keep_alive: u16,
) -> End {
    // [MQTT-3.1.2-24]: one and a half times the keep-alive without a control packet.
    let grace = (keep_alive > 0).then(|| Duration::from_millis(u64::from(keep_alive) * 1500));
    let mut deadline = grace.map(|g| Instant::now() + g);
    let mut chunk = vec![0u8; READ_CHUNK];
    loop {
        let mut used = 0;
        loop {
            match decode_limited(&buf[used..], shared.limits.max_packet_size) {
                Ok(Some((p, n))) => {
                    used += n;
                    deadline = grace.map(|g| Instant::now() + g);
                    match shared.handle(id, conn, p) {
                        Step::Continue => {}
                        Step::Disconnect => return End::Disconnect,
                        Step::Close(why) => return End::Violation(why.to_string()),
                    }
                }
                Ok(None) => break,
                Err(e) => return End::Violation(e.to_string()),
            }
        }
        buf.drain(..used);
        let read = rd.read(&mut chunk);
        let n = match deadline {
            Some(d) => match tokio::time::timeout_at(d, read).await {
                Ok(r) => r,
                Err(_) => {
                    return End::Violation(format!(
                        "nothing received for 1.5 times the keep-alive of {keep_alive} s"
                    ))
                }
            },
            None => read.await,
        };
        match n {
            Ok(0) | Err(_) => return End::Closed,
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
        }
    }
}

async fn write_loop(
    shared: &Shared,
    wr: &mut OwnedWriteHalf,
    id: &str,
    conn: u64,
    wake: &Notify,
) -> End {
    let mut out = Vec::new();
    loop {
        out.clear();
        if !shared.fill(id, conn, &mut out) {
            return End::TakenOver;
        }
        if out.is_empty() {
            wake.notified().await;
            continue;
        }
        if wr.write_all(&out).await.is_err() {
            return End::Closed;
        }
    }
}
