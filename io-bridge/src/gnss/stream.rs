//! Streaming decoder for a receiver port carrying any mix of NMEA (`$`), Unicore /
//! NovAtel ASCII (`#`) and UBX (`0xB5 0x62`) frames.
//!
//! Feed it byte slices as they arrive, split anywhere; it yields decoded
//! [`Message`]s and structured [`DecodeError`]s. Memory is two fixed buffers
//! (about 2 KiB); nothing is allocated.
//!
//! Resynchronisation: bytes outside a frame are counted and reported once as
//! [`DecodeError::Garbage`] when the next frame starts. A frame start byte inside
//! an ASCII line ends that line as truncated and starts the new frame. A UBX
//! frame whose checksum fails (or whose length is implausible) is re-scanned
//! from the byte after its sync character, so a corrupted length field cannot
//! swallow the good frames behind it.

use super::nmea::{self, Sentence};
use super::ubx::{self, NavPvt, RelPosNed};
use super::unicore::{self, Log};
use super::{DecodeError, ErrorClass, Protocol};

/// Longest ASCII line accepted (bytes from `$`/`#` to the checksum, without CR LF).
pub const MAX_ASCII_LINE: usize = 1024;
/// Largest UBX payload decoded from a buffer; bigger frames are checksummed in
/// passing and reported as [`UbxMessage::Other`].
pub const MAX_UBX_PAYLOAD: usize = 1024;
/// Larger UBX lengths than this are taken as a corrupted header.
pub const MAX_UBX_LEN: usize = 8192;

const BUF: usize = if MAX_ASCII_LINE > MAX_UBX_PAYLOAD + 7 {
    MAX_ASCII_LINE
} else {
    MAX_UBX_PAYLOAD + 7
};

/// A decoded UBX frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UbxMessage {
    NavPvt(NavPvt),
    RelPosNed(RelPosNed),
    /// Any other frame whose checksum matched.
    Other {
        class: u8,
        id: u8,
        len: u16,
    },
}

/// One decoded frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Message {
    Nmea(Sentence),
    Unicore(Log),
    Ubx(UbxMessage),
}

/// Running counters of a decoder.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecoderStats {
    /// Frames that passed checksum and decoding.
    pub frames: u64,
    pub checksum_errors: u64,
    pub framing_errors: u64,
    pub content_errors: u64,
    /// Bytes that belonged to no frame.
    pub garbage_bytes: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Idle,
    Ascii,
    SkipLine,
    UbxSync2,
    UbxHeader,
    UbxPayload {
        len: usize,
    },
    UbxSkip {
        class: u8,
        id: u8,
        len: u16,
        left: usize,
        ck: (u8, u8),
    },
}

/// For fixed-size messages with the wrong length: the kind and the expected size.
fn fixed_len(class: u8, id: u8, len: usize) -> Option<(super::MessageKind, usize)> {
    use super::MessageKind;
    match (class, id) {
        (ubx::CLASS_NAV, ubx::ID_NAV_PVT) if len != ubx::LEN_NAV_PVT => {
            Some((MessageKind::NavPvt, ubx::LEN_NAV_PVT))
        }
        (ubx::CLASS_NAV, ubx::ID_NAV_RELPOSNED)
            if len != ubx::LEN_RELPOSNED_V1 && len != ubx::LEN_RELPOSNED_V0 =>
        {
            Some((MessageKind::RelPosNed, ubx::LEN_RELPOSNED_V1))
        }
        _ => None,
    }
}

/// The streaming decoder. See the module docs.
pub struct Decoder {
    state: State,
    buf: [u8; BUF],
    len: usize,
    replay: [u8; BUF],
    replay_pos: usize,
    replay_len: usize,
    garbage: usize,
    stats: DecoderStats,
}

impl Default for Decoder {
    fn default() -> Self {
        Self::new()
    }
}

impl Decoder {
    pub const fn new() -> Self {
        Self {
            state: State::Idle,
            buf: [0; BUF],
            len: 0,
            replay: [0; BUF],
            replay_pos: 0,
            replay_len: 0,
            garbage: 0,
            stats: DecoderStats {
                frames: 0,
                checksum_errors: 0,
                framing_errors: 0,
                content_errors: 0,
                garbage_bytes: 0,
            },
        }
    }

    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// Decodes `input`. The returned iterator must be run to its end to consume
    /// all of `input`; bytes of an unfinished frame stay buffered for the next call.
    pub fn feed<'d, 'i>(&'d mut self, input: &'i [u8]) -> Feed<'d, 'i> {
        Feed {
            dec: self,
            input,
            pos: 0,
        }
    }

    /// Drops any partial frame (the link was lost). Returns the truncation it
    /// represents, if any, and counts it.
    pub fn reset(&mut self) -> Option<DecodeError> {
        let err = match self.state {
            State::Idle => None,
            State::Ascii | State::SkipLine => Some(DecodeError::Truncated {
                protocol: self.ascii_protocol(),
                bytes: self.len,
            }),
            _ => Some(DecodeError::Truncated {
                protocol: Protocol::Ubx,
                bytes: self.len + 1,
            }),
        };
        self.state = State::Idle;
        self.len = 0;
        self.replay_pos = 0;
        self.replay_len = 0;
        self.garbage = 0;
        if let Some(e) = err {
            self.count(&e);
        }
        err
    }

    fn ascii_protocol(&self) -> Protocol {
        if self.buf[0] == b'#' {
            Protocol::Unicore
        } else {
            Protocol::Nmea
        }
    }

    fn count(&mut self, e: &DecodeError) {
        match e.class() {
            ErrorClass::Checksum => self.stats.checksum_errors += 1,
            ErrorClass::Framing => self.stats.framing_errors += 1,
            ErrorClass::Content => self.stats.content_errors += 1,
            // Garbage bytes are counted as they arrive.
            ErrorClass::Garbage => {}
        }
    }

    fn emit(&mut self, r: Result<Message, DecodeError>) -> Option<Result<Message, DecodeError>> {
        match &r {
            Ok(_) => self.stats.frames += 1,
            Err(e) => self.count(e),
        }
        Some(r)
    }

    fn take_garbage(&mut self) -> Option<Result<Message, DecodeError>> {
        if self.garbage == 0 {
            return None;
        }
        let bytes = core::mem::take(&mut self.garbage);
        Some(Err(DecodeError::Garbage { bytes }))
    }

    fn junk(&mut self, n: usize) {
        self.garbage += n;
        self.stats.garbage_bytes += n as u64;
    }

    /// Re-scan `buf[from..to]` before any further input.
    fn schedule_replay(&mut self, from: usize, to: usize) {
        let n = to.saturating_sub(from);
        let rem = self.replay_len - self.replay_pos;
        if n + rem > BUF {
            // Cannot happen (see module invariants); drop the replay rather than panic.
            return;
        }
        self.replay.copy_within(self.replay_pos..self.replay_len, n);
        self.replay[..n].copy_from_slice(&self.buf[from..to]);
        self.replay_pos = 0;
        self.replay_len = n + rem;
    }

    fn start_ascii(&mut self, b: u8) {
        self.buf[0] = b;
        self.len = 1;
        self.state = State::Ascii;
    }

    /// Idle-state handling of one byte.
    fn idle(&mut self, b: u8) -> Option<Result<Message, DecodeError>> {
        match b {
            b'$' | b'#' => {
                self.start_ascii(b);
                self.take_garbage()
            }
            0xB5 => {
                self.state = State::UbxSync2;
                self.take_garbage()
            }
            b'\r' | b'\n' => None,
            _ => {
                self.junk(1);
                None
            }
        }
    }

    #[inline]
    fn step(&mut self, b: u8) -> Option<Result<Message, DecodeError>> {
        // Most bytes only extend a line or a payload: take them here, without a call
        // (splitting the states into methods had cost the mixed stream 7-10 %).
        match self.state {
            State::Ascii
                if matches!(b, 0x20..=0x7E)
                    && b != b'$'
                    && b != b'#'
                    && self.len < MAX_ASCII_LINE =>
            {
                self.buf[self.len] = b;
                self.len += 1;
                return None;
            }
            State::UbxPayload { len } if self.len + 1 < 5 + len + 2 => {
                self.buf[self.len] = b;
                self.len += 1;
                return None;
            }
            _ => {}
        }
        match self.state {
            State::Idle => self.idle(b),
            State::Ascii => self.ascii(b),
            State::SkipLine => self.skip_line(b),
            State::UbxSync2 => self.ubx_sync2(b),
            State::UbxHeader => self.ubx_header(b),
            State::UbxPayload { len } => self.ubx_payload(b, len),
            State::UbxSkip {
                class,
                id,
                len,
                left,
                ck,
            } => self.ubx_skip(b, class, id, len, left, ck),
        }
    }

    /// A byte of an ASCII line (NMEA `$...`, Unicore `#...`).
    fn ascii(&mut self, b: u8) -> Option<Result<Message, DecodeError>> {
        match b {
            b'\r' | b'\n' => {
                self.state = State::Idle;
                let line = &self.buf[..self.len];
                let r = if line[0] == b'#' {
                    unicore::parse_log(line).map(Message::Unicore)
                } else {
                    nmea::parse_sentence(line).map(Message::Nmea)
                };
                self.emit(r)
            }
            b'$' | b'#' | 0xB5 => {
                let e = DecodeError::Truncated {
                    protocol: self.ascii_protocol(),
                    bytes: self.len,
                };
                if b == 0xB5 {
                    self.state = State::UbxSync2;
                } else {
                    self.start_ascii(b);
                }
                self.emit(Err(e))
            }
            0x20..=0x7E => {
                if self.len >= MAX_ASCII_LINE {
                    let e = DecodeError::TooLong {
                        protocol: self.ascii_protocol(),
                        limit: MAX_ASCII_LINE,
                    };
                    self.state = State::SkipLine;
                    return self.emit(Err(e));
                }
                self.buf[self.len] = b;
                self.len += 1;
                None
            }
            _ => {
                let e = DecodeError::Truncated {
                    protocol: self.ascii_protocol(),
                    bytes: self.len,
                };
                self.state = State::Idle;
                self.junk(1);
                self.emit(Err(e))
            }
        }
    }

    /// Skipping the rest of an over-long line.
    fn skip_line(&mut self, b: u8) -> Option<Result<Message, DecodeError>> {
        match b {
            b'\r' | b'\n' => self.state = State::Idle,
            b'$' | b'#' => self.start_ascii(b),
            0xB5 => self.state = State::UbxSync2,
            _ => {}
        }
        None
    }

    /// After 0xB5: the second UBX sync byte, or the 0xB5 was noise.
    fn ubx_sync2(&mut self, b: u8) -> Option<Result<Message, DecodeError>> {
        if b == ubx::SYNC[1] {
            self.buf[0] = b;
            self.len = 1;
            self.state = State::UbxHeader;
            None
        } else {
            // The 0xB5 was noise; look at this byte afresh.
            self.state = State::Idle;
            self.junk(1);
            self.idle(b)
        }
    }

    /// UBX class, id and length; over-long and wrongly sized frames are refused here.
    fn ubx_header(&mut self, b: u8) -> Option<Result<Message, DecodeError>> {
        self.buf[self.len] = b;
        self.len += 1;
        if self.len < 5 {
            return None;
        }
        let (class, id) = (self.buf[1], self.buf[2]);
        let len = u16::from_le_bytes([self.buf[3], self.buf[4]]);
        let ulen = usize::from(len);
        if ulen > MAX_UBX_LEN {
            self.state = State::Idle;
            self.schedule_replay(1, 5);
            return self.emit(Err(DecodeError::UbxLengthTooLarge { class, id, len }));
        }
        // Messages of fixed size are checked at the header, so a corrupted
        // length costs no waiting for bytes that will never match.
        if let Some((kind, expected)) = fixed_len(class, id, ulen) {
            self.state = State::Idle;
            self.schedule_replay(1, 5);
            return self.emit(Err(DecodeError::BadLength {
                kind,
                len: ulen,
                expected,
            }));
        }
        if ulen > MAX_UBX_PAYLOAD {
            self.state = State::UbxSkip {
                class,
                id,
                len,
                left: ulen,
                ck: ubx::fletcher8(&self.buf[1..5]),
            };
        } else {
            self.state = State::UbxPayload { len: ulen };
        }
        None
    }

    /// A UBX payload (and checksum) kept in the buffer, decoded at its end.
    fn ubx_payload(&mut self, b: u8, len: usize) -> Option<Result<Message, DecodeError>> {
        self.buf[self.len] = b;
        self.len += 1;
        if self.len < 5 + len + 2 {
            return None;
        }
        self.state = State::Idle;
        let (a, bb) = ubx::fletcher8(&self.buf[1..5 + len]);
        let got = (self.buf[5 + len], self.buf[6 + len]);
        if (a, bb) != got {
            self.schedule_replay(1, self.len);
            return self.emit(Err(DecodeError::BadChecksum {
                protocol: Protocol::Ubx,
                expected: u32::from(u16::from_be_bytes([a, bb])),
                got: u32::from(u16::from_be_bytes([got.0, got.1])),
            }));
        }
        let (class, id) = (self.buf[1], self.buf[2]);
        let payload = &self.buf[5..5 + len];
        let r = match (class, id) {
            (ubx::CLASS_NAV, ubx::ID_NAV_PVT) => NavPvt::decode(payload).map(UbxMessage::NavPvt),
            (ubx::CLASS_NAV, ubx::ID_NAV_RELPOSNED) => {
                RelPosNed::decode(payload).map(UbxMessage::RelPosNed)
            }
            _ => Ok(UbxMessage::Other {
                class,
                id,
                len: len as u16,
            }),
        };
        self.emit(r.map(Message::Ubx))
    }

    /// A UBX frame too long to keep: checksummed in passing, reported as `Other`.
    fn ubx_skip(
        &mut self,
        b: u8,
        class: u8,
        id: u8,
        len: u16,
        left: usize,
        ck: (u8, u8),
    ) -> Option<Result<Message, DecodeError>> {
        if left > 0 {
            let a = ck.0.wrapping_add(b);
            self.state = State::UbxSkip {
                class,
                id,
                len,
                left: left - 1,
                ck: (a, ck.1.wrapping_add(a)),
            };
            return None;
        }
        // First checksum byte arrives with left == 0: stash it in buf.
        if self.len == 5 {
            self.buf[5] = b;
            self.len = 6;
            return None;
        }
        self.state = State::Idle;
        let got = (self.buf[5], b);
        if got != ck {
            return self.emit(Err(DecodeError::BadChecksum {
                protocol: Protocol::Ubx,
                expected: u32::from(u16::from_be_bytes([ck.0, ck.1])),
                got: u32::from(u16::from_be_bytes([got.0, got.1])),
            }));
        }
        self.emit(Ok(Message::Ubx(UbxMessage::Other { class, id, len })))
    }
}

/// Iterator returned by [`Decoder::feed`].
pub struct Feed<'d, 'i> {
    dec: &'d mut Decoder,
    input: &'i [u8],
    pos: usize,
}

impl Iterator for Feed<'_, '_> {
    type Item = Result<Message, DecodeError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            let b = if self.dec.replay_pos < self.dec.replay_len {
                let b = self.dec.replay[self.dec.replay_pos];
                self.dec.replay_pos += 1;
                if self.dec.replay_pos == self.dec.replay_len {
                    self.dec.replay_pos = 0;
                    self.dec.replay_len = 0;
                }
                b
            } else if let Some(&b) = self.input.get(self.pos) {
                self.pos += 1;
                b
            } else {
                return None;
            };
            if let Some(ev) = self.dec.step(b) {
                return Some(ev);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gnss::ubx::{CarrSoln, encode_frame};

    const GGA: &[u8] =
        b"$GPGGA,092725.00,4717.11399,N,00833.91590,E,1,08,1.01,499.6,M,48.0,M,,*5B\r\n";
    const HDT: &[u8] = b"$GPHDT,75.5664,T*36\r\n";
    const UNI: &[u8] = b"#UNIHEADINGA,78,GPS,FINE,2428,116060000,0,0,18,11;SOL_COMPUTED,NARROW_INT,1.4773,179.0284,-2.4202,0.0000,0.8259,1.0921,\"999\",27,21,21,15,3,01,3,f3*5d424350\r\n";

    fn pvt_frame() -> ([u8; 100], usize) {
        let mut p = NavPvt {
            itow_ms: 1000,
            fix_type: 3,
            lat_1e7_deg: 471_234_567,
            lon_1e7_deg: 85_678_901,
            ..NavPvt::default()
        };
        p.set_solution(true, true, CarrSoln::Fixed);
        let mut out = [0u8; 100];
        let n = encode_frame(1, 7, &p.encode_payload(), &mut out).unwrap();
        (out, n)
    }

    fn collect(dec: &mut Decoder, input: &[u8]) -> Vec<Result<Message, DecodeError>> {
        dec.feed(input).collect()
    }

    #[test]
    fn mixed_stream_and_missing_cr() {
        let (pvt, n) = pvt_frame();
        let mut s = Vec::new();
        s.extend_from_slice(GGA);
        s.extend_from_slice(&pvt[..n]);
        s.extend_from_slice(UNI);
        // HDT terminated by a bare LF.
        s.extend_from_slice(&HDT[..HDT.len() - 2]);
        s.push(b'\n');
        let mut d = Decoder::new();
        let ev = collect(&mut d, &s);
        assert_eq!(ev.len(), 4, "{ev:?}");
        assert!(matches!(ev[0], Ok(Message::Nmea(Sentence::Gga(_)))));
        assert!(matches!(ev[1], Ok(Message::Ubx(UbxMessage::NavPvt(_)))));
        assert!(matches!(ev[2], Ok(Message::Unicore(Log::Attitude(_)))));
        assert!(matches!(ev[3], Ok(Message::Nmea(Sentence::Hdt(_)))));
        assert_eq!(d.stats().frames, 4);
        assert_eq!(d.stats().garbage_bytes, 0);
    }

    #[test]
    fn garbage_is_counted_and_reported_once_at_resync() {
        let mut d = Decoder::new();
        let mut s = b"\x00\x17noise".to_vec();
        s.extend_from_slice(HDT);
        let ev = collect(&mut d, &s);
        assert_eq!(ev[0], Err(DecodeError::Garbage { bytes: 7 }));
        assert!(matches!(ev[1], Ok(Message::Nmea(Sentence::Hdt(_)))));
        assert_eq!(d.stats().garbage_bytes, 7);
    }

    #[test]
    fn truncated_line_then_good_line() {
        let mut d = Decoder::new();
        let mut s = GGA[..30].to_vec();
        s.extend_from_slice(HDT);
        let ev = collect(&mut d, &s);
        assert_eq!(
            ev[0],
            Err(DecodeError::Truncated {
                protocol: Protocol::Nmea,
                bytes: 30
            })
        );
        assert!(matches!(ev[1], Ok(Message::Nmea(Sentence::Hdt(_)))));
        assert_eq!(d.stats().framing_errors, 1);
    }

    #[test]
    fn corrupted_pvt_length_is_rejected_at_the_header() {
        let (pvt, n) = pvt_frame();
        let mut bad = pvt;
        bad[4] = 0x58;
        bad[5] = 0x02;
        let mut s = bad[..n].to_vec();
        s.extend_from_slice(HDT);
        let ev = collect(&mut Decoder::new(), &s);
        assert!(matches!(
            ev[0],
            Err(DecodeError::BadLength {
                len: 600,
                expected: 92,
                ..
            })
        ));
        assert!(matches!(
            ev.last(),
            Some(Ok(Message::Nmea(Sentence::Hdt(_))))
        ));
    }

    #[test]
    fn corrupted_ubx_length_does_not_swallow_following_frames() {
        let (pvt, n) = pvt_frame();
        let mut bad = pvt;
        // An unknown message claiming 600 bytes: the frames inside are re-scanned
        // once the checksum fails.
        bad[2] = 0x02;
        bad[3] = 0x13;
        bad[4] = 0x58;
        bad[5] = 0x02;
        let mut s = bad[..n].to_vec();
        for _ in 0..10 {
            s.extend_from_slice(HDT);
            s.extend_from_slice(&pvt[..n]);
        }
        let mut d = Decoder::new();
        let ev = collect(&mut d, &s);
        let good = ev.iter().filter(|e| e.is_ok()).count();
        let pvts = ev
            .iter()
            .filter(|e| matches!(e, Ok(Message::Ubx(UbxMessage::NavPvt(_)))))
            .count();
        assert_eq!(good, 20, "{ev:?}");
        assert_eq!(pvts, 10, "{ev:?}");
        assert!(ev.iter().any(|e| matches!(
            e,
            Err(DecodeError::BadChecksum {
                protocol: Protocol::Ubx,
                ..
            })
        )));
    }

    #[test]
    fn over_long_line_reported_and_skipped() {
        let mut d = Decoder::new();
        let mut s = vec![b'$'];
        s.extend(std::iter::repeat_n(b'A', MAX_ASCII_LINE + 10));
        s.extend_from_slice(b"\r\n");
        s.extend_from_slice(HDT);
        let ev = collect(&mut d, &s);
        assert_eq!(
            ev[0],
            Err(DecodeError::TooLong {
                protocol: Protocol::Nmea,
                limit: MAX_ASCII_LINE
            })
        );
        assert!(matches!(ev[1], Ok(Message::Nmea(Sentence::Hdt(_)))));
        assert_eq!(ev.len(), 2);
    }

    #[test]
    fn large_ubx_frames_are_checked_in_passing() {
        let payload = vec![0x5Au8; MAX_UBX_PAYLOAD + 100];
        let mut frame = vec![0u8; payload.len() + 8];
        let n = encode_frame(0x02, 0x15, &payload, &mut frame).unwrap();
        let mut d = Decoder::new();
        let ev = collect(&mut d, &frame[..n]);
        assert_eq!(
            ev,
            vec![Ok(Message::Ubx(UbxMessage::Other {
                class: 0x02,
                id: 0x15,
                len: (MAX_UBX_PAYLOAD + 100) as u16
            }))]
        );
        frame[100] ^= 1;
        let ev = collect(&mut d, &frame[..n]);
        assert!(matches!(ev[0], Err(DecodeError::BadChecksum { .. })));
    }

    #[test]
    fn byte_by_byte_equals_whole() {
        let (pvt, n) = pvt_frame();
        let mut s = Vec::new();
        s.extend_from_slice(GGA);
        s.extend_from_slice(&pvt[..n]);
        s.extend_from_slice(UNI);
        let whole: Vec<_> = Decoder::new().feed(&s).collect();
        let mut d = Decoder::new();
        let mut split = Vec::new();
        for b in &s {
            split.extend(d.feed(std::slice::from_ref(b)));
        }
        assert_eq!(whole, split);
    }

    #[test]
    fn reset_reports_partial_frame() {
        let mut d = Decoder::new();
        assert_eq!(collect(&mut d, &GGA[..20]), vec![]);
        assert_eq!(
            d.reset(),
            Some(DecodeError::Truncated {
                protocol: Protocol::Nmea,
                bytes: 20
            })
        );
        assert_eq!(d.reset(), None);
    }
}
