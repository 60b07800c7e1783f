//! DYNAMIXEL Protocol 2.0, as the ROBOTIS e-Manual gives it ("Protocol 2.0": instruction and
//! status packets, packet process; "CRC Calculation"): the framing only, pure (no I/O, no
//! allocation), for a drive loop that writes an instruction and reads its status packets within
//! a deadline, and for the emulated servos that answer it.
//!
//! - An instruction packet is `[FF FF FD 00, id, len_l, len_h, instruction, params..., crc_l,
//!   crc_h]`; a status packet `[FF FF FD 00, id, len_l, len_h, 0x55, error, params..., crc_l,
//!   crc_h]`. Length counts the instruction, the parameters (the error byte too in a status) and
//!   the CRC: `params + 3` (`+ 4` for a status). Multi-byte values are little-endian.
//! - **Byte stuffing**: from the instruction field to the last parameter, wherever `FF FF FD`
//!   appears a `FD` is added after it; the length and the CRC are those of the stuffed packet,
//!   and the receiver removes the added `FD` after checking the CRC.
//! - The CRC is CRC-16 with polynomial 0x8005, initial value 0, no reflection, no final XOR (the
//!   manual's table; CRC-16/UMTS in the catalogues, check value 0xFEE8), over the whole packet
//!   before the CRC, header included.
//! - Broadcast id 0xFE: no status for Write; Sync Read answers with one status per listed id, in
//!   the order listed; Sync Write is never answered.
//!
//! The [`xseries`] module is the X-series control table (XL430-W250, XM430, XC430: the same
//! addresses) and its units.

pub mod xseries;

/// The header (with the reserved byte) that starts every packet.
pub const HEADER: [u8; 4] = [0xFF, 0xFF, 0xFD, 0x00];

/// The broadcast id: every device executes the packet.
pub const BROADCAST_ID: u8 = 0xFE;

/// The highest id a device may have (0 to 252).
pub const MAX_ID: u8 = 252;

/// Bytes before the parameters of an instruction packet (header, id, length, instruction).
pub const INSTRUCTION_OVERHEAD: usize = 8;

/// Bytes of a status packet besides its parameters: header, id, length, instruction, error and
/// the CRC.
pub const STATUS_OVERHEAD: usize = 11;

/// The largest packet this crate builds or takes apart, bytes (stuffing included).
pub const MAX_PACKET: usize = 160;

/// Instruction numbers (the manual's table).
pub mod instruction {
    /// Is a device with this id there (model number and firmware in the answer)?
    pub const PING: u8 = 0x01;
    /// Read from the control table: `[address (2), length (2)]`.
    pub const READ: u8 = 0x02;
    /// Write to the control table: `[address (2), data...]`.
    pub const WRITE: u8 = 0x03;
    /// Write registered for a later Action.
    pub const REG_WRITE: u8 = 0x04;
    /// Execute the registered write.
    pub const ACTION: u8 = 0x05;
    /// Factory reset.
    pub const FACTORY_RESET: u8 = 0x06;
    /// Reboot.
    pub const REBOOT: u8 = 0x08;
    /// Clear (multi-turn information, errors).
    pub const CLEAR: u8 = 0x10;
    /// The instruction field of every status packet.
    pub const STATUS: u8 = 0x55;
    /// Read the same address and length from several devices: `[address (2), length (2),
    /// ids...]`, broadcast.
    pub const SYNC_READ: u8 = 0x82;
    /// Write the same address and length to several devices: `[address (2), length (2), (id,
    /// data...)...]`, broadcast, unanswered.
    pub const SYNC_WRITE: u8 = 0x83;
    /// Read different addresses from several devices.
    pub const BULK_READ: u8 = 0x92;
    /// Write different addresses to several devices.
    pub const BULK_WRITE: u8 = 0x93;
}

/// The status packet's error field: bit 7 the alert (the device has a hardware error: read its
/// Hardware Error Status), bits 0-6 the error number of this instruction.
pub mod error {
    /// The alert bit.
    pub const ALERT: u8 = 0x80;
    /// Failed to process the instruction.
    pub const RESULT_FAIL: u8 = 0x01;
    /// Undefined instruction, or Action without Reg Write.
    pub const INSTRUCTION: u8 = 0x02;
    /// The instruction's CRC does not match.
    pub const CRC: u8 = 0x03;
    /// The data is outside the item's range.
    pub const DATA_RANGE: u8 = 0x04;
    /// The data is shorter than the item.
    pub const DATA_LENGTH: u8 = 0x05;
    /// The data is outside the item's limit.
    pub const DATA_LIMIT: u8 = 0x06;
    /// Read-only or undefined address, or EEPROM written while the torque is on.
    pub const ACCESS: u8 = 0x07;

    /// The manual's name of an error number.
    pub const fn name(number: u8) -> &'static str {
        match number {
            0 => "no error",
            RESULT_FAIL => "result fail",
            INSTRUCTION => "instruction error",
            CRC => "CRC error",
            DATA_RANGE => "data range error",
            DATA_LENGTH => "data length error",
            DATA_LIMIT => "data limit error",
            ACCESS => "access error",
            _ => "unknown error",
        }
    }
}

/// CRC-16 of the manual (polynomial 0x8005, initial 0) over `bytes`, continuing from `crc`.
pub const fn crc16_update(mut crc: u16, bytes: &[u8]) -> u16 {
    let mut i = 0;
    while i < bytes.len() {
        crc ^= (bytes[i] as u16) << 8;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x8005
            } else {
                crc << 1
            };
            bit += 1;
        }
        i += 1;
    }
    crc
}

/// CRC-16 of the manual over `bytes`.
pub const fn crc16(bytes: &[u8]) -> u16 {
    crc16_update(0, bytes)
}

/// Why a packet could not be built or taken apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// The bytes do not start with the header.
    #[error("no packet header (FF FF FD 00)")]
    Header,
    /// Fewer bytes than the packet's length field says (or than a packet's smallest).
    #[error("incomplete packet: {got} of {needed} bytes")]
    Short {
        /// Bytes there.
        got: usize,
        /// Bytes the packet needs.
        needed: usize,
    },
    /// The length field is impossible (below the smallest packet or above [`MAX_PACKET`]).
    #[error("impossible length field {declared}")]
    Length {
        /// The field's value.
        declared: usize,
    },
    /// The CRC does not match.
    #[error("CRC {received:#06x}, computed {computed:#06x}")]
    Crc {
        /// The packet's.
        received: u16,
        /// Over its bytes.
        computed: u16,
    },
    /// A status was expected and the instruction field is something else.
    #[error("instruction field {got:#04x} where a status (0x55) was expected")]
    NotStatus {
        /// The field's value.
        got: u8,
    },
    /// A packet would exceed [`MAX_PACKET`].
    #[error("a packet of more than {MAX_PACKET} bytes")]
    TooLong,
}

/// A packet built in a fixed buffer (stuffed, with its length and CRC).
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct Packet {
    bytes: [u8; MAX_PACKET],
    len: usize,
}

impl core::fmt::Debug for Packet {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "Packet({:02X?})", self.as_bytes())
    }
}

impl Packet {
    /// The bytes to send.
    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes[..self.len]
    }

    /// A packet for `id` whose instruction field is `instruction` and whose fields after it are
    /// `fields` (a status's error byte is its first field), stuffed, with length and CRC.
    fn build(id: u8, instruction: u8, fields: &[&[u8]]) -> Result<Self, FrameError> {
        let mut bytes = [0u8; MAX_PACKET];
        bytes[..4].copy_from_slice(&HEADER);
        bytes[4] = id;
        bytes[7] = instruction;
        let mut len = 8;
        for field in fields {
            for &byte in *field {
                if len + 3 > MAX_PACKET {
                    return Err(FrameError::TooLong);
                }
                bytes[len] = byte;
                len += 1;
                // Stuffing: the range starts at the instruction (index 7).
                if len >= 10 && bytes[len - 3..len] == [0xFF, 0xFF, 0xFD] {
                    bytes[len] = 0xFD;
                    len += 1;
                }
            }
        }
        let length_field = (len - 7 + 2) as u16;
        bytes[5..7].copy_from_slice(&length_field.to_le_bytes());
        let crc = crc16(&bytes[..len]);
        bytes[len..len + 2].copy_from_slice(&crc.to_le_bytes());
        Ok(Self {
            bytes,
            len: len + 2,
        })
    }

    /// An instruction packet with `params`.
    pub fn instruction(id: u8, instruction: u8, params: &[u8]) -> Result<Self, FrameError> {
        Self::build(id, instruction, &[params])
    }

    /// A status packet from `id` with `error` and `params` (what a device sends).
    pub fn status(id: u8, error: u8, params: &[u8]) -> Result<Self, FrameError> {
        Self::build(id, instruction::STATUS, &[&[error], params])
    }

    /// Ping `id`.
    pub fn ping(id: u8) -> Self {
        Self::fixed(Self::instruction(id, instruction::PING, &[]))
    }

    /// Read `length` bytes at `address` of `id`.
    pub fn read(id: u8, address: u16, length: u16) -> Self {
        let [a0, a1] = address.to_le_bytes();
        let [l0, l1] = length.to_le_bytes();
        Self::fixed(Self::instruction(id, instruction::READ, &[a0, a1, l0, l1]))
    }

    /// Write `data` at `address` of `id`.
    pub fn write(id: u8, address: u16, data: &[u8]) -> Result<Self, FrameError> {
        Self::build(id, instruction::WRITE, &[&address.to_le_bytes(), data])
    }

    /// Sync Read of `length` bytes at `address` from `ids`, answered in their order.
    pub fn sync_read(address: u16, length: u16, ids: &[u8]) -> Result<Self, FrameError> {
        Self::build(
            BROADCAST_ID,
            instruction::SYNC_READ,
            &[&address.to_le_bytes(), &length.to_le_bytes(), ids],
        )
    }

    /// Sync Write of `N` bytes at `address`: `(id, data)` for each device.
    pub fn sync_write<const N: usize>(
        address: u16,
        data: &[(u8, [u8; N])],
    ) -> Result<Self, FrameError> {
        let mut params = [0u8; MAX_PACKET];
        let stride = N + 1;
        if 4 + data.len() * stride > MAX_PACKET {
            return Err(FrameError::TooLong);
        }
        params[..2].copy_from_slice(&address.to_le_bytes());
        params[2..4].copy_from_slice(&(N as u16).to_le_bytes());
        for (i, (id, bytes)) in data.iter().enumerate() {
            let at = 4 + i * stride;
            params[at] = *id;
            params[at + 1..at + stride].copy_from_slice(bytes);
        }
        Self::build(
            BROADCAST_ID,
            instruction::SYNC_WRITE,
            &[&params[..4 + data.len() * stride]],
        )
    }

    /// A packet whose parameters cannot exceed the buffer.
    fn fixed(built: Result<Self, FrameError>) -> Self {
        match built {
            Ok(packet) => packet,
            // Unreachable: at most 4 parameters.
            Err(_) => Self {
                bytes: [0; MAX_PACKET],
                len: 0,
            },
        }
    }
}

/// A packet taken apart: its id, its instruction field, and the fields after it, unstuffed (a
/// status's first is its error byte).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Frame<'a> {
    /// The packet id.
    pub id: u8,
    /// The instruction field.
    pub instruction: u8,
    /// Everything between the instruction field and the CRC, byte stuffing removed.
    pub fields: &'a [u8],
}

/// A status packet taken apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Status<'a> {
    /// The device that answered.
    pub id: u8,
    /// Its error field (bit 7 the alert, bits 0-6 the error number).
    pub error: u8,
    /// Its parameters, unstuffed.
    pub params: &'a [u8],
}

impl Status<'_> {
    /// The alert bit: the device has a hardware error (read its Hardware Error Status).
    pub fn alert(&self) -> bool {
        self.error & error::ALERT != 0
    }

    /// The error number (0: the instruction was processed).
    pub fn error_number(&self) -> u8 {
        self.error & !error::ALERT
    }
}

/// The first index in `bytes` where a header starts, or where a header may be starting at the
/// end (a partial header); `bytes.len()` when nowhere.
pub fn find_header(bytes: &[u8]) -> usize {
    (0..bytes.len())
        .find(|&i| {
            let n = HEADER.len().min(bytes.len() - i);
            bytes[i..i + n] == HEADER[..n]
        })
        .unwrap_or(bytes.len())
}

/// The whole length of the packet `bytes` starts with, from its length field: `None` until the
/// 7 bytes that hold it have arrived. `bytes` must start with the header.
pub fn packet_len(bytes: &[u8]) -> Option<Result<usize, FrameError>> {
    if bytes.len() < 7 {
        return None;
    }
    if bytes[..4] != HEADER {
        return Some(Err(FrameError::Header));
    }
    let declared = usize::from(u16::from_le_bytes([bytes[5], bytes[6]]));
    if declared < 3 || 7 + declared > MAX_PACKET {
        return Some(Err(FrameError::Length { declared }));
    }
    Some(Ok(7 + declared))
}

/// Takes apart the packet at the start of `bytes` (exactly one packet's bytes or more): header,
/// length, CRC checked, then the byte stuffing removed in place.
pub fn parse(bytes: &mut [u8]) -> Result<Frame<'_>, FrameError> {
    let total = match packet_len(bytes) {
        None => {
            return Err(FrameError::Short {
                got: bytes.len(),
                needed: 10,
            });
        }
        Some(total) => total?,
    };
    if bytes.len() < total {
        return Err(FrameError::Short {
            got: bytes.len(),
            needed: total,
        });
    }
    let received = u16::from_le_bytes([bytes[total - 2], bytes[total - 1]]);
    let computed = crc16(&bytes[..total - 2]);
    if received != computed {
        return Err(FrameError::Crc { received, computed });
    }
    // Unstuff the fields after the instruction (index 8 to the CRC) in place: a FD that comes
    // right after FF FF FD (found from the instruction field on, in the bytes as received) is
    // the sender's stuffing. The window keeps the received bytes the writes overwrite.
    let end = total - 2;
    let mut window = [0u8, 0u8, bytes[7]];
    let mut write = 8;
    for (seen, read) in (1..).zip(8..end) {
        let byte = bytes[read];
        let stuffing = seen >= 3 && window == [0xFF, 0xFF, 0xFD] && byte == 0xFD;
        if !stuffing {
            bytes[write] = byte;
            write += 1;
        }
        window = [window[1], window[2], byte];
    }
    Ok(Frame {
        id: bytes[4],
        instruction: bytes[7],
        fields: &bytes[8..write],
    })
}

/// Takes apart a status packet (see [`parse`]).
pub fn parse_status(bytes: &mut [u8]) -> Result<Status<'_>, FrameError> {
    let frame = parse(bytes)?;
    if frame.instruction != instruction::STATUS {
        return Err(FrameError::NotStatus {
            got: frame.instruction,
        });
    }
    let Some((&error, params)) = frame.fields.split_first() else {
        return Err(FrameError::Length { declared: 3 });
    };
    Ok(Status {
        id: frame.id,
        error,
        params,
    })
}

/// Bytes of a status packet with `params` parameters (no stuffing).
pub const fn status_len(params: usize) -> usize {
    STATUS_OVERHEAD + params
}

/// Bytes of an instruction packet with `params` parameters (no stuffing).
pub const fn instruction_len(params: usize) -> usize {
    INSTRUCTION_OVERHEAD + params + 2
}

#[cfg(test)]
mod tests;
