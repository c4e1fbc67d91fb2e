//! Modbus RTU frames: exception codes, errors, requests (encode), responses (decode
//! against the request that asked). Sans-IO: bytes in, frames out.

use core::fmt;

use super::{
    FC_READ_HOLDING, FC_WRITE_MULTIPLE, FC_WRITE_SINGLE, MAX_FRAME, MAX_READ, MAX_WRITE,
    crc_in_frame, crc16,
};

/// Modbus exception code carried in an exception response (function | 0x80).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ExceptionCode(pub u8);

impl ExceptionCode {
    pub const ILLEGAL_FUNCTION: Self = Self(0x01);
    pub const ILLEGAL_DATA_ADDRESS: Self = Self(0x02);
    pub const ILLEGAL_DATA_VALUE: Self = Self(0x03);
    pub const SERVER_DEVICE_FAILURE: Self = Self(0x04);
    pub const ACKNOWLEDGE: Self = Self(0x05);
    pub const SERVER_DEVICE_BUSY: Self = Self(0x06);
    pub const MEMORY_PARITY_ERROR: Self = Self(0x08);
    pub const GATEWAY_PATH_UNAVAILABLE: Self = Self(0x0A);
    pub const GATEWAY_TARGET_NO_RESPONSE: Self = Self(0x0B);

    /// Name from the Modbus application protocol specification, section 7.
    pub fn name(self) -> &'static str {
        match self.0 {
            0x01 => "illegal function",
            0x02 => "illegal data address",
            0x03 => "illegal data value",
            0x04 => "server device failure",
            0x05 => "acknowledge",
            0x06 => "server device busy",
            0x08 => "memory parity error",
            0x0A => "gateway path unavailable",
            0x0B => "gateway target device failed to respond",
            _ => "non-standard exception",
        }
    }
}

impl fmt::Display for ExceptionCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:#04x} ({})", self.0, self.name())
    }
}

/// Everything that can go wrong with one Modbus transaction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ModbusError {
    #[error("bad CRC: computed {expected:#06x}, frame carries {got:#06x}")]
    BadCrc { expected: u16, got: u16 },
    #[error("slave {slave} answered function {function:#04x} with exception {code}")]
    Exception {
        slave: u8,
        function: u8,
        code: ExceptionCode,
    },
    #[error("no response within the response timeout")]
    Timeout,
    #[error("response truncated: {got} bytes received")]
    Truncated { got: usize },
    #[error("echo of the write does not match the request")]
    EchoMismatch,
    #[error("byte count {got} does not match {expected} requested")]
    BadByteCount { expected: usize, got: usize },
    #[error("frame of {len} bytes is too short or too long")]
    BadLength { len: usize },
    #[error("illegal request: {0}")]
    BadRequest(&'static str),
    #[error("a transaction is already in progress")]
    Busy,
    #[error("the bus has not been silent for 3.5 characters yet")]
    BusNotIdle,
}

/// A master request. FC16 values live in a fixed array.
// Fixed-size on purpose: no allocation per transaction.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Request {
    ReadHolding {
        slave: u8,
        start: u16,
        count: u16,
    },
    WriteSingle {
        slave: u8,
        addr: u16,
        value: u16,
    },
    WriteMultiple {
        slave: u8,
        start: u16,
        count: u16,
        values: [u16; MAX_WRITE],
    },
}

impl Request {
    /// FC16 request from a slice (1..=123 values).
    pub fn write_multiple(slave: u8, start: u16, values: &[u16]) -> Result<Self, ModbusError> {
        if values.is_empty() || values.len() > MAX_WRITE {
            return Err(ModbusError::BadRequest("FC16 writes 1..=123 registers"));
        }
        let mut v = [0u16; MAX_WRITE];
        v[..values.len()].copy_from_slice(values);
        Ok(Self::WriteMultiple {
            slave,
            start,
            count: values.len() as u16,
            values: v,
        })
    }

    pub fn slave(&self) -> u8 {
        match *self {
            Self::ReadHolding { slave, .. }
            | Self::WriteSingle { slave, .. }
            | Self::WriteMultiple { slave, .. } => slave,
        }
    }

    pub fn function(&self) -> u8 {
        match self {
            Self::ReadHolding { .. } => FC_READ_HOLDING,
            Self::WriteSingle { .. } => FC_WRITE_SINGLE,
            Self::WriteMultiple { .. } => FC_WRITE_MULTIPLE,
        }
    }

    /// Length of the normal (non-exception) response frame.
    pub fn response_len(&self) -> usize {
        match *self {
            Self::ReadHolding { count, .. } => 5 + 2 * count as usize,
            Self::WriteSingle { .. } | Self::WriteMultiple { .. } => 8,
        }
    }

    /// Whether a slave answers this request (address 0 is broadcast: no answer).
    pub fn expects_response(&self) -> bool {
        self.slave() != 0
    }

    fn validate(&self) -> Result<(), ModbusError> {
        match *self {
            Self::ReadHolding { slave, count, .. } => {
                if slave == 0 {
                    return Err(ModbusError::BadRequest("FC03 cannot be broadcast"));
                }
                if count == 0 || count > MAX_READ {
                    return Err(ModbusError::BadRequest("FC03 reads 1..=125 registers"));
                }
            }
            Self::WriteSingle { .. } => {}
            Self::WriteMultiple { count, .. } => {
                if count == 0 || count as usize > MAX_WRITE {
                    return Err(ModbusError::BadRequest("FC16 writes 1..=123 registers"));
                }
            }
        }
        if self.slave() > 247 {
            return Err(ModbusError::BadRequest("slave address must be 0..=247"));
        }
        Ok(())
    }

    /// Encode into `out`, CRC appended; returns the frame length.
    pub fn encode(&self, out: &mut [u8; MAX_FRAME]) -> Result<usize, ModbusError> {
        self.validate()?;
        out[0] = self.slave();
        out[1] = self.function();
        let n = match *self {
            Self::ReadHolding { start, count, .. } => {
                out[2..4].copy_from_slice(&start.to_be_bytes());
                out[4..6].copy_from_slice(&count.to_be_bytes());
                6
            }
            Self::WriteSingle { addr, value, .. } => {
                out[2..4].copy_from_slice(&addr.to_be_bytes());
                out[4..6].copy_from_slice(&value.to_be_bytes());
                6
            }
            Self::WriteMultiple {
                start,
                count,
                values,
                ..
            } => {
                out[2..4].copy_from_slice(&start.to_be_bytes());
                out[4..6].copy_from_slice(&count.to_be_bytes());
                out[6] = (count * 2) as u8;
                for (i, v) in values[..count as usize].iter().enumerate() {
                    out[7 + 2 * i..9 + 2 * i].copy_from_slice(&v.to_be_bytes());
                }
                7 + 2 * count as usize
            }
        };
        let crc = crc16(&out[..n]);
        out[n..n + 2].copy_from_slice(&crc.to_le_bytes());
        Ok(n + 2)
    }
}

/// A validated normal response.
// Fixed-size on purpose: no allocation per transaction.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Response {
    Registers {
        slave: u8,
        count: u16,
        values: [u16; MAX_READ as usize],
    },
    WriteSingle {
        slave: u8,
        addr: u16,
        value: u16,
    },
    WriteMultiple {
        slave: u8,
        start: u16,
        count: u16,
    },
}

impl Response {
    /// Registers read by FC03 (empty for write responses).
    pub fn registers(&self) -> &[u16] {
        match self {
            Self::Registers { count, values, .. } => &values[..*count as usize],
            _ => &[],
        }
    }
}

/// Decode a complete response frame (CRC included) to `req`.
pub fn decode_response(req: &Request, frame: &[u8]) -> Result<Response, ModbusError> {
    let len = frame.len();
    if !(5..=MAX_FRAME).contains(&len) {
        return Err(ModbusError::BadLength { len });
    }
    let expected = crc16(&frame[..len - 2]);
    let got = crc_in_frame(frame).unwrap_or(0);
    if expected != got {
        return Err(ModbusError::BadCrc { expected, got });
    }
    let slave = frame[0];
    let function = frame[1];
    if slave != req.slave() {
        return Err(ModbusError::EchoMismatch);
    }
    if function == req.function() | 0x80 {
        if len != 5 {
            return Err(ModbusError::BadLength { len });
        }
        return Err(ModbusError::Exception {
            slave,
            function: req.function(),
            code: ExceptionCode(frame[2]),
        });
    }
    if function != req.function() {
        return Err(ModbusError::EchoMismatch);
    }
    let be = |i: usize| u16::from_be_bytes([frame[i], frame[i + 1]]);
    match *req {
        Request::ReadHolding { count, .. } => {
            let bc = frame[2] as usize;
            if bc != 2 * count as usize {
                return Err(ModbusError::BadByteCount {
                    expected: 2 * count as usize,
                    got: bc,
                });
            }
            if len != 5 + bc {
                return Err(ModbusError::BadLength { len });
            }
            let mut values = [0u16; MAX_READ as usize];
            for (i, v) in values[..count as usize].iter_mut().enumerate() {
                *v = be(3 + 2 * i);
            }
            Ok(Response::Registers {
                slave,
                count,
                values,
            })
        }
        Request::WriteSingle { addr, value, .. } => {
            if len != 8 {
                return Err(ModbusError::BadLength { len });
            }
            if be(2) != addr || be(4) != value {
                return Err(ModbusError::EchoMismatch);
            }
            Ok(Response::WriteSingle { slave, addr, value })
        }
        Request::WriteMultiple { start, count, .. } => {
            if len != 8 {
                return Err(ModbusError::BadLength { len });
            }
            if be(2) != start || be(4) != count {
                return Err(ModbusError::EchoMismatch);
            }
            Ok(Response::WriteMultiple {
                slave,
                start,
                count,
            })
        }
    }
}
