//! A classic CAN 2.0 frame (11- or 29-bit identifier, 0..=8 data bytes) shared by the
//! slcan and SocketCAN back-ends. The bus trait the can-bridge drives (`CanBus`, with
//! its blocking waits) is I/O and lives in `io_bridge::fieldbus::can`.

/// Validated CAN identifier.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CanId {
    /// 11-bit, 0..=0x7FF.
    Standard(u16),
    /// 29-bit, 0..=0x1FFF_FFFF.
    Extended(u32),
}

impl CanId {
    pub fn standard(id: u16) -> Result<Self, CanError> {
        if id > 0x7FF {
            return Err(CanError::IdOutOfRange {
                id: u32::from(id),
                extended: false,
            });
        }
        Ok(Self::Standard(id))
    }

    pub fn extended(id: u32) -> Result<Self, CanError> {
        if id > 0x1FFF_FFFF {
            return Err(CanError::IdOutOfRange { id, extended: true });
        }
        Ok(Self::Extended(id))
    }

    pub fn raw(self) -> u32 {
        match self {
            Self::Standard(v) => u32::from(v),
            Self::Extended(v) => v,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CanError {
    #[error("CAN id {id:#x} out of range for a {} identifier", if *extended { "29-bit" } else { "11-bit" })]
    IdOutOfRange { id: u32, extended: bool },
    #[error("CAN data length {0} exceeds 8")]
    TooLong(usize),
}

/// One classic CAN frame. `len` is 0..=8; bytes past `len` are zero.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CanFrame {
    id: CanId,
    rtr: bool,
    len: u8,
    data: [u8; 8],
}

impl CanFrame {
    pub fn data_frame(id: CanId, data: &[u8]) -> Result<Self, CanError> {
        if data.len() > 8 {
            return Err(CanError::TooLong(data.len()));
        }
        let mut d = [0u8; 8];
        d[..data.len()].copy_from_slice(data);
        Ok(Self {
            id,
            rtr: false,
            len: data.len() as u8,
            data: d,
        })
    }

    pub fn remote_frame(id: CanId, len: u8) -> Result<Self, CanError> {
        if len > 8 {
            return Err(CanError::TooLong(len as usize));
        }
        Ok(Self {
            id,
            rtr: true,
            len,
            data: [0; 8],
        })
    }

    pub fn id(&self) -> CanId {
        self.id
    }

    pub fn is_remote(&self) -> bool {
        self.rtr
    }

    /// Data length code (requested length for a remote frame).
    pub fn len(&self) -> usize {
        self.len as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Data bytes (empty for a remote frame).
    pub fn data(&self) -> &[u8] {
        if self.rtr {
            &[]
        } else {
            &self.data[..self.len as usize]
        }
    }
}
