//! The Modbus RTU master: one request in flight, response timeout, inter-frame
//! silence on a serial line, length + CRC framing on a stream. Time is monotonic
//! microseconds passed in.

use super::*;

/// RTU character timing. Per the serial-line spec a character is 11 bits; at or
/// below 19200 baud the silences are 1.5 and 3.5 characters, above it they are fixed
/// at 750 us and 1750 us.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RtuTiming {
    /// Inter-frame silence t3.5 in microseconds.
    pub t35_us: u64,
    /// Inter-character timeout t1.5 in microseconds.
    pub t15_us: u64,
    /// Time to send one character in microseconds.
    pub char_us: u64,
}

impl RtuTiming {
    pub fn for_baud(baud: u32) -> Result<Self, ModbusError> {
        if !(300..=4_000_000).contains(&baud) {
            return Err(ModbusError::BadRequest("baud rate must be 300..=4000000"));
        }
        let char_us = (11_000_000u64).div_ceil(u64::from(baud));
        let (t15_us, t35_us) = if baud > 19_200 {
            (750, 1750)
        } else {
            ((char_us * 3).div_ceil(2), (char_us * 7).div_ceil(2))
        };
        Ok(Self {
            t35_us,
            t15_us,
            char_us,
        })
    }
}

/// How the master frames responses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Link {
    /// RS-485 serial line: silence of t3.5 ends a frame and separates requests.
    Serial(RtuTiming),
    /// Byte stream (TCP to a transparent DTU): framing by length and CRC only.
    Stream,
}

/// Counters a bridge reports for the wire.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MasterStats {
    pub requests: u64,
    pub responses_ok: u64,
    pub crc_errors: u64,
    pub timeouts: u64,
    pub exceptions: u64,
    /// Bytes discarded while looking for a response frame.
    pub noise_bytes: u64,
    /// Other malformed responses (bad length, echo mismatch, byte count).
    pub malformed: u64,
    /// Late replies to timed-out requests, dropped while the bus was held for them.
    pub late_replies: u64,
}

// Fixed-size on purpose: no allocation per transaction.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Idle,
    Awaiting { req: Request, deadline_us: u64 },
}

/// Modbus RTU master: one outstanding request at a time.
///
/// ```text
/// start(req, now) -> bytes to write;  feed(bytes, now) / poll(now) -> Some(result)
/// ```
/// `ready_at()` tells when the bus has been silent long enough for the next request.
#[derive(Debug, Clone)]
pub struct Master {
    link: Link,
    response_timeout_us: u64,
    state: State,
    rx: [u8; MAX_FRAME],
    rx_len: usize,
    last_rx_us: Option<u64>,
    tx_end_us: u64,
    requests_sent: bool,
    last_crc_error: Option<ModbusError>,
    last_other_error: Option<ModbusError>,
    /// Requests that timed out whose replies may still come (a slow slave, a host
    /// that did not read in time). A reply taken after such a timeout (the retry's,
    /// or the late one, same request) may be followed by the other one; it must not
    /// be taken for the next request's reply (same slave and function: a status word
    /// read as the fault register). So after such a reply the bus is held until the
    /// other reply came or [`LATE_HOLD_TIMEOUTS`] response timeouts passed.
    late_pending: u8,
    /// The slave of those requests, and when the last of them timed out (µs).
    late_slave: u8,
    late_since_us: u64,
    /// No new request before this (µs): waiting for a late reply.
    late_hold_until_us: u64,
    pub stats: MasterStats,
}

/// How long, in response timeouts, the bus is held for the second reply after a reply
/// that followed a timeout: the retry went out one timeout after the first request,
/// so its reply comes about one timeout after the first one.
pub const LATE_HOLD_TIMEOUTS: u64 = 2;

impl Master {
    pub fn new(link: Link, response_timeout_us: u64) -> Self {
        Self {
            link,
            response_timeout_us,
            state: State::Idle,
            rx: [0; MAX_FRAME],
            rx_len: 0,
            last_rx_us: None,
            tx_end_us: 0,
            requests_sent: false,
            last_crc_error: None,
            last_other_error: None,
            late_pending: 0,
            late_slave: 0,
            late_since_us: 0,
            late_hold_until_us: 0,
            stats: MasterStats::default(),
        }
    }

    pub fn link(&self) -> Link {
        self.link
    }

    pub fn is_idle(&self) -> bool {
        self.state == State::Idle
    }

    /// Earliest time a new request may be put on the wire.
    pub fn ready_at(&self) -> u64 {
        let line = match self.link {
            Link::Stream => self.tx_end_us,
            Link::Serial(t) => match (self.last_rx_us, self.requests_sent) {
                (None, false) => 0,
                (rx, _) => rx.unwrap_or(0).max(self.tx_end_us) + t.t35_us,
            },
        };
        line.max(self.late_hold_until_us)
    }

    /// Time for the rest of a frame whose first bytes came (then it is dropped).
    fn settle_us(&self) -> u64 {
        match self.link {
            Link::Serial(t) => t.t35_us,
            Link::Stream => 2_000,
        }
    }

    /// Begin a transaction at `now_us`: encodes the request into `out` and returns its
    /// length. The caller writes those bytes to the wire right away.
    pub fn start(
        &mut self,
        req: &Request,
        now_us: u64,
        out: &mut [u8; MAX_FRAME],
    ) -> Result<usize, ModbusError> {
        if !self.is_idle() {
            return Err(ModbusError::Busy);
        }
        if now_us < self.ready_at() {
            return Err(ModbusError::BusNotIdle);
        }
        let n = req.encode(out)?;
        let window = LATE_HOLD_TIMEOUTS * self.response_timeout_us;
        if self.late_pending > 0
            && (req.slave() != self.late_slave
                || (self.late_hold_until_us > 0 && now_us >= self.late_hold_until_us)
                || (self.late_hold_until_us == 0
                    && now_us >= self.late_since_us.saturating_add(window)))
        {
            // Another slave's reply cannot be taken for this one (address check), and
            // a reply later than the hold is not expected.
            self.late_pending = 0;
        }
        if self.late_pending == 0 {
            self.late_hold_until_us = 0;
        }
        // Anything still buffered belongs to an earlier, finished transaction.
        self.rx_len = 0;
        self.last_crc_error = None;
        self.last_other_error = None;
        let tx_time = match self.link {
            Link::Serial(t) => t.char_us * n as u64,
            Link::Stream => 0,
        };
        self.tx_end_us = now_us + tx_time;
        self.requests_sent = true;
        self.stats.requests += 1;
        if req.expects_response() {
            self.state = State::Awaiting {
                req: *req,
                deadline_us: self.tx_end_us + self.response_timeout_us,
            };
        }
        Ok(n)
    }

    /// Feed received bytes. Returns the outcome once the transaction ends.
    pub fn feed(&mut self, bytes: &[u8], now_us: u64) -> Option<Result<Response, ModbusError>> {
        let State::Awaiting { req, .. } = self.state else {
            // Nobody asked: bytes on an idle bus are noise, or the late reply held for.
            self.stats.noise_bytes += bytes.len() as u64;
            self.last_rx_us = Some(now_us);
            if self.late_pending > 0 && self.late_hold_until_us > now_us {
                self.late_pending -= 1;
                self.stats.late_replies += 1;
                if self.late_pending == 0 {
                    self.late_hold_until_us = now_us + self.settle_us();
                }
            }
            return None;
        };
        if let (Link::Serial(t), Some(last)) = (self.link, self.last_rx_us)
            && self.frame_pending()
            && now_us.saturating_sub(last) > t.t35_us
        {
            // A silence ended the previous partial frame: judge it before new bytes.
            if let Some(done) = self.finish_on_silence() {
                self.last_rx_us = Some(now_us);
                self.stats.noise_bytes += bytes.len() as u64;
                return Some(done);
            }
        }
        self.last_rx_us = Some(now_us);
        for (i, &b) in bytes.iter().enumerate() {
            if self.rx_len == MAX_FRAME {
                self.discard(1);
            }
            self.rx[self.rx_len] = b;
            self.rx_len += 1;
            if let Some(done) = self.scan(&req) {
                self.state = State::Idle;
                let rest = bytes.len() - (i + 1);
                if self.late_pending > 0 {
                    if rest > 0 {
                        // the other reply came in the same chunk
                        self.late_pending -= 1;
                        self.stats.late_replies += 1;
                    }
                    if self.late_pending > 0 {
                        self.late_hold_until_us =
                            now_us + LATE_HOLD_TIMEOUTS * self.response_timeout_us;
                    }
                }
                // Bytes after the accepted frame in this chunk are noise.
                self.stats.noise_bytes += rest as u64;
                return Some(done);
            }
        }
        None
    }

    /// Check the response timeout (and, on a serial line, the end-of-frame silence).
    pub fn poll(&mut self, now_us: u64) -> Option<Result<Response, ModbusError>> {
        let State::Awaiting { deadline_us, .. } = self.state else {
            return None;
        };
        if let (Link::Serial(t), Some(last)) = (self.link, self.last_rx_us)
            && self.frame_pending()
            && now_us.saturating_sub(last) > t.t35_us
            && let Some(done) = self.finish_on_silence()
        {
            return Some(done);
        }
        if now_us >= deadline_us {
            let slave = match self.state {
                State::Awaiting { req, .. } => req.slave(),
                State::Idle => 0,
            };
            let r = self.finish_timeout();
            if matches!(r, Err(ModbusError::Timeout | ModbusError::Truncated { .. })) {
                if self.late_pending > 0 && self.late_slave == slave {
                    self.late_pending = self.late_pending.saturating_add(1);
                } else {
                    self.late_pending = 1;
                    self.late_slave = slave;
                }
                self.late_since_us = now_us;
            }
            return Some(r);
        }
        None
    }

    /// Deadline of the outstanding request, if any.
    pub fn deadline(&self) -> Option<u64> {
        match self.state {
            State::Awaiting { deadline_us, .. } => Some(deadline_us),
            State::Idle => None,
        }
    }

    /// Abandon the outstanding transaction (link lost).
    pub fn abort(&mut self) {
        self.state = State::Idle;
        self.rx_len = 0;
    }

    /// Bytes or a rejected candidate frame are waiting to be judged at a silence.
    fn frame_pending(&self) -> bool {
        self.rx_len > 0 || self.last_crc_error.is_some() || self.last_other_error.is_some()
    }

    fn discard(&mut self, n: usize) {
        let n = n.min(self.rx_len);
        self.rx.copy_within(n..self.rx_len, 0);
        self.rx_len -= n;
        self.stats.noise_bytes += n as u64;
    }

    /// Look for the response to `req` at the start of the buffer, dropping bytes that
    /// cannot begin it.
    fn scan(&mut self, req: &Request) -> Option<Result<Response, ModbusError>> {
        loop {
            if self.rx_len < 2 {
                if self.rx_len == 1 && self.rx[0] != req.slave() {
                    self.discard(1);
                }
                return None;
            }
            let (a, f) = (self.rx[0], self.rx[1]);
            if a != req.slave() || (f != req.function() && f != req.function() | 0x80) {
                self.discard(1);
                continue;
            }
            let need = if f & 0x80 != 0 { 5 } else { req.response_len() };
            if self.rx_len < need {
                return None;
            }
            match decode_response(req, &self.rx[..need]) {
                Ok(r) => {
                    self.stats.responses_ok += 1;
                    self.rx_len = 0;
                    return Some(Ok(r));
                }
                Err(e @ ModbusError::Exception { .. }) => {
                    self.stats.exceptions += 1;
                    self.rx_len = 0;
                    return Some(Err(e));
                }
                Err(e @ ModbusError::BadCrc { .. }) => {
                    // Maybe corruption, maybe a noise byte that looked like our
                    // address: remember and keep looking one byte on.
                    self.last_crc_error = Some(e);
                    self.discard(1);
                }
                Err(e) => {
                    self.last_other_error = Some(e);
                    self.discard(1);
                }
            }
        }
    }

    fn finish_on_silence(&mut self) -> Option<Result<Response, ModbusError>> {
        // Serial line: the frame ended. If it held a CRC failure, report it now.
        let got = self.rx_len;
        self.discard(got);
        let err = self.last_crc_error.take().or(self.last_other_error.take());
        match err {
            Some(e) => {
                self.count_error(&e);
                self.state = State::Idle;
                Some(Err(e))
            }
            None => None,
        }
    }

    fn finish_timeout(&mut self) -> Result<Response, ModbusError> {
        self.state = State::Idle;
        let partial = self.rx_len;
        self.discard(partial);
        let e = self
            .last_crc_error
            .take()
            .or(self.last_other_error.take())
            .unwrap_or(if partial > 0 {
                ModbusError::Truncated { got: partial }
            } else {
                ModbusError::Timeout
            });
        self.count_error(&e);
        Err(e)
    }

    fn count_error(&mut self, e: &ModbusError) {
        match e {
            ModbusError::BadCrc { .. } => self.stats.crc_errors += 1,
            ModbusError::Timeout => self.stats.timeouts += 1,
            _ => self.stats.malformed += 1,
        }
    }
}
