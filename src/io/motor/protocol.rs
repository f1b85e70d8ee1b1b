//! The motor controller's serial line protocol (interfaces.md), sans-IO: encoding the
//! daemon's `$ODDRV` drive sentences and decoding the controller's optional `$ODACK` and
//! `$ODSTA` replies from a byte stream. NMEA-style ASCII, XOR checksum of the characters
//! between `$` and `*` as two upper-case hex digits, lines ended by `\r\n`.

use crate::control::MotorCommand;
use thiserror::Error;

/// XOR of the bytes (the part between `$` and `*`).
pub fn checksum(body: &[u8]) -> u8 {
    body.iter().fold(0, |a, b| a ^ b)
}

/// Encodes a drive command: speed in mm/s and steering in centidegrees, rounded to nearest,
/// saturated to the i32 range; non-finite values encode as 0 (stop).
pub fn encode_drive(cmd: MotorCommand, seq: u32) -> String {
    let to_int = |v: f64| {
        if v.is_finite() {
            v.round().clamp(i32::MIN as f64, i32::MAX as f64) as i64
        } else {
            0
        }
    };
    let body = format!(
        "ODDRV,{},{},{}",
        to_int(cmd.speed_mps * 1000.0),
        to_int(cmd.steer_deg * 100.0),
        seq
    );
    format!("${body}*{:02X}\r\n", checksum(body.as_bytes()))
}

/// A sentence from the controller.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Reply {
    /// Acknowledges the drive sentence with this sequence number.
    Ack { seq: u32 },
    /// Battery voltage and fault bits.
    Status { battery_mv: u32, fault_bits: u32 },
}

#[derive(Clone, Debug, PartialEq, Eq, Error)]
pub enum ReplyError {
    #[error("line does not start with '$': {0:?}")]
    NoStart(String),
    #[error("missing or malformed checksum: {0:?}")]
    NoChecksum(String),
    #[error("checksum mismatch (computed {computed:02X}, line says {stated:02X}): {line:?}")]
    Checksum {
        computed: u8,
        stated: u8,
        line: String,
    },
    #[error("unknown sentence {0:?}")]
    Unknown(String),
    #[error("malformed {kind} fields: {line:?}")]
    Fields { kind: &'static str, line: String },
    #[error("line longer than {max} bytes discarded")]
    TooLong { max: usize },
}

/// Decodes one line (without its line ending).
pub fn decode_reply(line: &str) -> Result<Reply, ReplyError> {
    let body = line
        .strip_prefix('$')
        .ok_or_else(|| ReplyError::NoStart(line.to_string()))?;
    let (payload, sum) = body
        .rsplit_once('*')
        .ok_or_else(|| ReplyError::NoChecksum(line.to_string()))?;
    let stated = (sum.len() == 2)
        .then(|| u8::from_str_radix(sum, 16).ok())
        .flatten()
        .ok_or_else(|| ReplyError::NoChecksum(line.to_string()))?;
    let computed = checksum(payload.as_bytes());
    if computed != stated {
        return Err(ReplyError::Checksum {
            computed,
            stated,
            line: line.to_string(),
        });
    }
    let mut fields = payload.split(',');
    let kind = fields.next().unwrap_or_default();
    let rest: Vec<&str> = fields.collect();
    let num = |s: &str| s.parse::<u32>().ok();
    match (kind, rest.as_slice()) {
        ("ODACK", [seq]) => num(seq)
            .map(|seq| Reply::Ack { seq })
            .ok_or(ReplyError::Fields {
                kind: "ODACK",
                line: line.to_string(),
            }),
        ("ODSTA", [mv, faults]) => match (num(mv), num(faults)) {
            (Some(battery_mv), Some(fault_bits)) => Ok(Reply::Status {
                battery_mv,
                fault_bits,
            }),
            _ => Err(ReplyError::Fields {
                kind: "ODSTA",
                line: line.to_string(),
            }),
        },
        ("ODACK", _) => Err(ReplyError::Fields {
            kind: "ODACK",
            line: line.to_string(),
        }),
        ("ODSTA", _) => Err(ReplyError::Fields {
            kind: "ODSTA",
            line: line.to_string(),
        }),
        _ => Err(ReplyError::Unknown(line.to_string())),
    }
}

/// Splits a byte stream into lines, sans-IO: feed whatever the port delivered, take the
/// complete lines out. Lines end at `\n` (a preceding `\r` is dropped); a line longer than
/// `max_len` is discarded and reported so a noisy link cannot grow the buffer without bound.
#[derive(Debug)]
pub struct LineFramer {
    buf: Vec<u8>,
    max_len: usize,
    overflowed: bool,
}

/// What the framer produced.
#[derive(Debug, PartialEq, Eq)]
pub enum Framed {
    Line(String),
    /// A line exceeded the maximum length and was dropped.
    Overlong,
}

impl LineFramer {
    pub fn new(max_len: usize) -> Self {
        Self {
            buf: Vec::new(),
            max_len,
            overflowed: false,
        }
    }

    /// Feeds bytes and appends every complete line (or overflow report) to `out`.
    pub fn push(&mut self, bytes: &[u8], out: &mut Vec<Framed>) {
        for &b in bytes {
            if b == b'\n' {
                if self.overflowed {
                    out.push(Framed::Overlong);
                } else {
                    if self.buf.last() == Some(&b'\r') {
                        self.buf.pop();
                    }
                    out.push(Framed::Line(
                        String::from_utf8_lossy(&self.buf).into_owned(),
                    ));
                }
                self.buf.clear();
                self.overflowed = false;
            } else if self.buf.len() >= self.max_len {
                self.overflowed = true;
                self.buf.clear();
            } else if !self.overflowed {
                self.buf.push(b);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drive_sentences_are_rounded_signed_and_checksummed() {
        let s = encode_drive(
            MotorCommand {
                speed_mps: 1.2346,
                steer_deg: -12.346,
            },
            7,
        );
        assert!(s.starts_with("$ODDRV,1235,-1235,7*"), "{s}");
        assert!(s.ends_with("\r\n"));
        let body = &s[1..s.find('*').unwrap()];
        let sum = &s[s.find('*').unwrap() + 1..s.len() - 2];
        assert_eq!(
            u8::from_str_radix(sum, 16).unwrap(),
            checksum(body.as_bytes())
        );
        assert_eq!(sum, sum.to_uppercase());
        assert_eq!(
            encode_drive(MotorCommand::STOP, u32::MAX),
            format!(
                "$ODDRV,0,0,4294967295*{:02X}\r\n",
                checksum(b"ODDRV,0,0,4294967295")
            )
        );
        let nan = encode_drive(
            MotorCommand {
                speed_mps: f64::NAN,
                steer_deg: f64::INFINITY,
            },
            1,
        );
        assert!(nan.starts_with("$ODDRV,0,0,1*"));
    }

    #[test]
    fn exact_halves_round_away_from_zero() {
        // 0.0625 m/s = 62.5 mm/s and 0.125 deg = 12.5 centideg are exact in binary.
        let s = encode_drive(
            MotorCommand {
                speed_mps: 0.0625,
                steer_deg: -0.125,
            },
            0,
        );
        assert!(s.starts_with("$ODDRV,63,-13,0*"), "{s}");
    }

    #[test]
    fn replies_decode_and_bad_ones_are_typed_errors() {
        let ack = format!("$ODACK,42*{:02X}", checksum(b"ODACK,42"));
        assert_eq!(decode_reply(&ack), Ok(Reply::Ack { seq: 42 }));
        let sta = format!("$ODSTA,12100,3*{:02X}", checksum(b"ODSTA,12100,3"));
        assert_eq!(
            decode_reply(&sta),
            Ok(Reply::Status {
                battery_mv: 12100,
                fault_bits: 3
            })
        );
        assert!(matches!(
            decode_reply("$ODACK,42*00"),
            Err(ReplyError::Checksum { .. })
        ));
        assert!(matches!(
            decode_reply("ODACK,42*00"),
            Err(ReplyError::NoStart(_))
        ));
        assert!(matches!(
            decode_reply("$ODACK,42"),
            Err(ReplyError::NoChecksum(_))
        ));
        let bad = format!("$ODACK,x*{:02X}", checksum(b"ODACK,x"));
        assert!(matches!(decode_reply(&bad), Err(ReplyError::Fields { .. })));
        let unk = format!("$ODXYZ*{:02X}", checksum(b"ODXYZ"));
        assert!(matches!(decode_reply(&unk), Err(ReplyError::Unknown(_))));
    }

    #[test]
    fn framer_splits_partial_reads_and_bounds_overlong_lines() {
        let mut f = LineFramer::new(16);
        let mut out = Vec::new();
        f.push(b"$ODA", &mut out);
        assert!(out.is_empty());
        f.push(b"CK,1*00\r\n$OD", &mut out);
        assert_eq!(out, vec![Framed::Line("$ODACK,1*00".into())]);
        out.clear();
        f.push(&[b'x'; 40], &mut out);
        f.push(b"\nok\n", &mut out);
        assert_eq!(out, vec![Framed::Overlong, Framed::Line("ok".into())]);
    }
}
