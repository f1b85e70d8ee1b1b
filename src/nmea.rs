//! NMEA 0183 from GPS receivers, sans-IO: framing a raw byte stream into sentences (tolerant
//! of what real receivers and serial links deliver: binary noise between sentences, a doubled
//! `$`, sentences cut off by a receiver restart, empty fields), checksum checking, and decoding
//! of the position-bearing sentences (GGA, RMC, GLL; VTG and GSA are understood and counted)
//! with the `nmea` crate, from any talker (GP, GN, GL, GA, BD, ...). Bad sentences are counted
//! by kind and skipped; nothing here is fatal.

use serde::Serialize;

/// The longest sentence accepted. NMEA 0183 says 82 characters; some receivers exceed it
/// (proprietary sentences, long GSV), so allow some slack before calling a line garbage.
pub const MAX_SENTENCE_LEN: usize = 120;

/// Why a sentence was not used.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Reject {
    /// The checksum does not match.
    Checksum,
    /// Cut off: no checksum, a new `$` or binary noise before the end, or over-long.
    Truncated,
    /// A well-formed sentence of a type we do not use (GSV, proprietary, ...).
    Unsupported,
    /// Anything else (fields the decoder refused).
    Other,
}

/// Counters for `odbot gps` and the daemon's telemetry.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Counts {
    pub checksum: u64,
    pub truncated: u64,
    pub unsupported: u64,
    pub other: u64,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Stats {
    /// Sentences seen (used or not).
    pub sentences: u64,
    /// Sentences that decoded (position-bearing or not).
    pub used: u64,
    pub rejected: Counts,
}

impl Stats {
    pub fn count(&mut self, r: Result<(), Reject>) {
        self.sentences += 1;
        match r {
            Ok(()) => self.used += 1,
            Err(Reject::Checksum) => self.rejected.checksum += 1,
            Err(Reject::Truncated) => self.rejected.truncated += 1,
            Err(Reject::Unsupported) => self.rejected.unsupported += 1,
            Err(Reject::Other) => self.rejected.other += 1,
        }
    }
}

/// What the framer found in the byte stream.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Frame {
    /// A complete line starting at `$` (without the line ending).
    Sentence(String),
    /// A sentence that was cut off.
    Truncated,
}

/// Splits a byte stream into NMEA sentences. Bytes outside a sentence are skipped; a `$`
/// inside a sentence restarts it (the part before is reported truncated); a non-printable byte
/// inside a sentence truncates it.
#[derive(Debug, Default)]
pub struct Framer {
    buf: Vec<u8>,
    in_sentence: bool,
}

impl Framer {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn push(&mut self, bytes: &[u8], out: &mut Vec<Frame>) {
        for &b in bytes {
            match b {
                b'$' | b'!' => {
                    // A doubled `$` ("$$GPGGA") is one start, not a truncated sentence.
                    if self.in_sentence && self.buf.len() > 1 {
                        out.push(Frame::Truncated);
                    }
                    self.buf.clear();
                    self.buf.push(b);
                    self.in_sentence = true;
                }
                b'\r' | b'\n' => {
                    if self.in_sentence && self.buf.len() > 1 {
                        out.push(Frame::Sentence(
                            String::from_utf8_lossy(&self.buf).into_owned(),
                        ));
                    }
                    self.buf.clear();
                    self.in_sentence = false;
                }
                0x20..=0x7e if self.in_sentence => {
                    if self.buf.len() >= MAX_SENTENCE_LEN {
                        out.push(Frame::Truncated);
                        self.buf.clear();
                        self.in_sentence = false;
                    } else {
                        self.buf.push(b);
                    }
                }
                _ => {
                    if self.in_sentence {
                        out.push(Frame::Truncated);
                        self.buf.clear();
                        self.in_sentence = false;
                    }
                }
            }
        }
    }

    /// End of input: a sentence still open is truncated.
    pub fn finish(&mut self, out: &mut Vec<Frame>) {
        if self.in_sentence && self.buf.len() > 1 {
            out.push(Frame::Truncated);
        }
        self.buf.clear();
        self.in_sentence = false;
    }
}

/// A decoded position report (interfaces.md `odbot gps --json`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Position {
    /// Talker and type, e.g. `GNGGA`.
    pub sentence: String,
    /// `hh:mm:ss.sss`
    pub time: Option<String>,
    /// `YYYY-MM-DD` (RMC only).
    pub date: Option<String>,
    pub lat: f64,
    pub lon: f64,
    pub fix_quality: Option<u8>,
    pub satellites: Option<u32>,
    pub hdop: Option<f64>,
    pub speed_mps: Option<f64>,
    pub course_deg: Option<f64>,
    /// Whether the receiver reports a valid fix (GGA quality > 0, RMC/GLL status A).
    #[serde(skip)]
    pub valid: bool,
}

/// The outcome of one sentence.
#[derive(Clone, Debug, PartialEq)]
pub enum Decoded {
    Position(Position),
    /// A true heading (HDT) from a GNSS compass or gyro, degrees clockwise from north.
    Heading {
        sentence: String,
        heading_deg: f64,
    },
    /// Understood but carries no position we use (VTG, GSA, or a sentence without a fix).
    Other {
        sentence: String,
    },
}

fn checksum_ok(line: &str) -> Result<&str, Reject> {
    let body = line.get(1..).ok_or(Reject::Truncated)?;
    let (payload, sum) = body.rsplit_once('*').ok_or(Reject::Truncated)?;
    if sum.len() != 2 {
        return Err(Reject::Truncated);
    }
    let stated = u8::from_str_radix(sum, 16).map_err(|_| Reject::Truncated)?;
    let computed = payload.bytes().fold(0u8, |a, b| a ^ b);
    if computed != stated {
        return Err(Reject::Checksum);
    }
    Ok(payload)
}

fn fix_quality(t: nmea::sentences::FixType) -> u8 {
    use nmea::sentences::FixType::*;
    match t {
        Invalid => 0,
        Gps => 1,
        DGps => 2,
        Pps => 3,
        Rtk => 4,
        FloatRtk => 5,
        Estimated => 6,
        Manual => 7,
        Simulation => 8,
    }
}

fn time_str(t: Option<chrono::NaiveTime>) -> Option<String> {
    use chrono::Timelike;
    t.map(|t| {
        let ms = t.nanosecond() / 1_000_000;
        format!(
            "{:02}:{:02}:{:02}.{:03}",
            t.hour(),
            t.minute(),
            t.second(),
            ms.min(999)
        )
    })
}

fn date_str(d: Option<chrono::NaiveDate>) -> Option<String> {
    use chrono::Datelike;
    d.map(|d| format!("{:04}-{:02}-{:02}", d.year(), d.month(), d.day()))
}

const KNOTS_TO_MPS: f64 = 0.514_444_444;

/// The decimal an f32 field was written as (1.03, not 1.0299999713897705): the `nmea` crate
/// parses HDOP, speed and course as f32.
fn decimal(x: f32) -> f64 {
    x.to_string().parse().unwrap_or(f64::from(x))
}

/// Checks and decodes one sentence.
pub fn decode(line: &str) -> Result<Decoded, Reject> {
    let payload = checksum_ok(line)?;
    let head = payload.split(',').next().unwrap_or_default();
    if head.len() < 5 || !head.is_ascii() {
        return Err(Reject::Unsupported);
    }
    let kind = &head[head.len() - 3..];
    if !matches!(kind, "GGA" | "RMC" | "GLL" | "VTG" | "GSA" | "HDT") {
        return Err(Reject::Unsupported);
    }
    let parsed = nmea::parse_str(line).map_err(|e| match e {
        nmea::Error::Unsupported(_) | nmea::Error::DisabledSentence => Reject::Unsupported,
        nmea::Error::ChecksumMismatch { .. } => Reject::Checksum,
        _ => Reject::Other,
    })?;
    let sentence = head.to_string();
    use nmea::ParseResult as P;
    if let P::HDT(h) = &parsed {
        return Ok(match h.heading.map(decimal) {
            Some(heading_deg)
                if heading_deg.is_finite() && (0.0..=360.0).contains(&heading_deg) =>
            {
                Decoded::Heading {
                    sentence,
                    heading_deg: heading_deg.rem_euclid(360.0),
                }
            }
            Some(_) => return Err(Reject::Other),
            None => Decoded::Other { sentence },
        });
    }
    let pos = match parsed {
        P::GGA(g) => {
            let quality = g.fix_type.map(fix_quality);
            match (g.latitude, g.longitude) {
                (Some(lat), Some(lon)) => Some(Position {
                    sentence: sentence.clone(),
                    time: time_str(g.fix_time),
                    date: None,
                    lat,
                    lon,
                    fix_quality: quality,
                    satellites: g.fix_satellites,
                    hdop: g.hdop.map(decimal),
                    speed_mps: None,
                    course_deg: None,
                    valid: quality.is_some_and(|q| q > 0),
                }),
                _ => None,
            }
        }
        P::RMC(r) => match (r.lat, r.lon) {
            (Some(lat), Some(lon)) => Some(Position {
                sentence: sentence.clone(),
                time: time_str(r.fix_time),
                date: date_str(r.fix_date),
                lat,
                lon,
                fix_quality: None,
                satellites: None,
                hdop: None,
                speed_mps: r.speed_over_ground.map(|k| decimal(k) * KNOTS_TO_MPS),
                course_deg: r.true_course.map(decimal),
                valid: r.status_of_fix != nmea::sentences::rmc::RmcStatusOfFix::Invalid,
            }),
            _ => None,
        },
        P::GLL(g) => match (g.latitude, g.longitude) {
            (Some(lat), Some(lon)) => Some(Position {
                sentence: sentence.clone(),
                time: time_str(g.fix_time),
                date: None,
                lat,
                lon,
                fix_quality: None,
                satellites: None,
                hdop: None,
                speed_mps: None,
                course_deg: None,
                valid: g.valid,
            }),
            _ => None,
        },
        _ => None,
    };
    Ok(match pos {
        Some(p)
            if p.lat.is_finite()
                && p.lon.is_finite()
                && p.lat.abs() <= 90.0
                && p.lon.abs() <= 180.0 =>
        {
            Decoded::Position(p)
        }
        Some(_) => return Err(Reject::Other),
        None => Decoded::Other { sentence },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frames(bytes: &[u8]) -> Vec<Frame> {
        let mut f = Framer::new();
        let mut out = Vec::new();
        f.push(bytes, &mut out);
        f.finish(&mut out);
        out
    }

    #[test]
    fn framer_survives_noise_doubled_dollar_and_cut_sentences() {
        let out =
            frames(b"\xff\x00garbage$$GPGGA,1*00\r\n$GPRMC,12\xb5\x62$GNGLL,x*11\r\n$GPGGA,cut");
        assert_eq!(
            out,
            vec![
                Frame::Sentence("$GPGGA,1*00".into()),
                Frame::Truncated,
                Frame::Sentence("$GNGLL,x*11".into()),
                Frame::Truncated,
            ]
        );
        let long = [b"$GPGSV,".as_slice(), &[b'1'; 200], b"\r\n"].concat();
        assert_eq!(frames(&long), vec![Frame::Truncated]);
    }

    #[test]
    fn gga_rmc_gll_decode_from_any_talker_to_1e7_degrees() {
        let gga = "$GPGGA,092750.000,5321.6802,N,00630.3372,W,1,8,1.03,61.7,M,55.2,M,,*76";
        let Ok(Decoded::Position(p)) = decode(gga) else {
            panic!("{:?}", decode(gga))
        };
        assert!((p.lat - (53.0 + 21.6802 / 60.0)).abs() < 1e-7);
        assert!((p.lon + (6.0 + 30.3372 / 60.0)).abs() < 1e-7);
        assert_eq!(p.fix_quality, Some(1));
        assert_eq!(p.satellites, Some(8));
        assert_eq!(p.time.as_deref(), Some("09:27:50.000"));
        assert!(p.valid);
        for talker in ["GN", "GL", "GA", "BD"] {
            let body = format!(
                "{talker}RMC,225446.33,A,4916.45,N,12311.12,W,000.5,054.7,191194,020.3,E,A"
            );
            let sum = body.bytes().fold(0u8, |a, b| a ^ b);
            let line = format!("${body}*{sum:02X}");
            let Ok(Decoded::Position(p)) = decode(&line) else {
                panic!("{talker}: {:?}", decode(&line))
            };
            assert_eq!(p.date.as_deref(), Some("1994-11-19"));
            assert!((p.speed_mps.unwrap() - 0.5 * KNOTS_TO_MPS).abs() < 1e-6);
            assert_eq!(p.course_deg, Some(54.7));
            assert_eq!(
                decode(gga).ok().and_then(|d| match d {
                    Decoded::Position(p) => p.hdop,
                    _ => None,
                }),
                Some(1.03)
            );
        }
    }

    #[test]
    fn no_fix_and_empty_fields_are_not_positions() {
        let body = "GPGGA,092750.000,,,,,0,0,,,M,,M,,";
        let sum = body.bytes().fold(0u8, |a, b| a ^ b);
        let line = format!("${body}*{sum:02X}");
        assert!(
            matches!(decode(&line), Ok(Decoded::Other { .. })),
            "{:?}",
            decode(&line)
        );
        let body = "GPRMC,225446,V,4916.45,N,12311.12,W,,,191194,,";
        let sum = body.bytes().fold(0u8, |a, b| a ^ b);
        let line = format!("${body}*{sum:02X}");
        match decode(&line) {
            Ok(Decoded::Position(p)) => assert!(!p.valid),
            Ok(Decoded::Other { .. }) => {}
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn hdt_gives_a_true_heading_from_any_talker() {
        for (body, want) in [("GPHDT,274.07,T", 274.07), ("GNHDT,0.5,T", 0.5)] {
            let sum = body.bytes().fold(0u8, |a, b| a ^ b);
            match decode(&format!("${body}*{sum:02X}")) {
                Ok(Decoded::Heading { heading_deg, .. }) => {
                    assert!((heading_deg - want).abs() < 1e-9, "{body}: {heading_deg}")
                }
                other => panic!("{body}: {other:?}"),
            }
        }
        let body = "GPHDT,,T";
        let sum = body.bytes().fold(0u8, |a, b| a ^ b);
        assert!(matches!(
            decode(&format!("${body}*{sum:02X}")),
            Ok(Decoded::Other { .. })
        ));
    }

    #[test]
    fn bad_sentences_are_classified() {
        assert_eq!(decode("$GPGGA,092750.000*00"), Err(Reject::Checksum));
        assert_eq!(decode("$GPGGA,092750.000"), Err(Reject::Truncated));
        assert_eq!(decode("$GPGGA,0927*Z1"), Err(Reject::Truncated));
        let body = "GPGSV,3,1,11,03,03,111,00";
        let sum = body.bytes().fold(0u8, |a, b| a ^ b);
        assert_eq!(
            decode(&format!("${body}*{sum:02X}")),
            Err(Reject::Unsupported)
        );
        let body = "GPGGA,notatime,xx";
        let sum = body.bytes().fold(0u8, |a, b| a ^ b);
        assert_eq!(decode(&format!("${body}*{sum:02X}")), Err(Reject::Other));
        let mut s = Stats::default();
        s.count(Ok(()));
        s.count(Err(Reject::Checksum));
        assert_eq!((s.sentences, s.used, s.rejected.checksum), (2, 1, 1));
    }
}
