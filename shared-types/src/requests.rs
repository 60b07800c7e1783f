//! Requests to the loops: faults, re-arms and dumps ([`Request`]) and the controller's run-time
//! parameters ([`ParameterRequest`], [`ParameterResponse`]).

use crate::*;

/// What a [`Request`] asks for.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RequestKind {
    /// Re-arm the plant out of safe stop (the explicit re-arm rule; always honoured).
    Rearm = 1,
    /// Fault injection: add `delay_ns` of busy compute time to each of the next `ticks` loop
    /// iterations of `target`.
    Delay = 2,
    /// Fault injection: the plant publishes `ticks` corrupted sensor samples ([`Corruption`]).
    CorruptSensor = 3,
    /// Fault injection: the controller publishes `ticks` corrupted commands ([`Corruption`]:
    /// NaN or out-of-range voltages, or a bad header).
    CorruptCommand = 4,
    /// Ask the logger's black box (`logger.mode = "blackbox"`) to write the last
    /// `logger.blackbox_window_s` seconds now, as a fault would (always honoured; refused by a
    /// logger that records everything).
    Dump = 5,
}

impl RequestKind {
    /// The process that carries out a corruption request: the publisher of the stream it
    /// corrupts (`None` for the other kinds).
    pub fn corrupted_by(self) -> Option<ProcessId> {
        match self {
            Self::CorruptSensor => Some(ProcessId::Plant),
            Self::CorruptCommand => Some(ProcessId::Controller),
            Self::Rearm | Self::Delay | Self::Dump => None,
        }
    }

    /// Decodes the raw value carried in a [`Request`]; `None` for an unknown value.
    pub fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            1 => Some(Self::Rearm),
            2 => Some(Self::Delay),
            3 => Some(Self::CorruptSensor),
            4 => Some(Self::CorruptCommand),
            5 => Some(Self::Dump),
            _ => None,
        }
    }
}

/// How a fault-injected sensor sample is corrupted.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Corruption {
    /// Pose and velocity are NaN.
    NotANumber = 1,
    /// Pose and velocity are finite but far out of physical range (1e9).
    OutOfRange = 2,
    /// The values are right but the header's sequence number goes backwards (the previous
    /// sample's minus one).
    SequenceBackwards = 3,
    /// The values are right but the header's stamp lies 1 s in the future.
    FutureStamp = 4,
}

/// How far in the future a [`Corruption::FutureStamp`] stamps a sample, ns (1 s).
pub const FUTURE_STAMP_OFFSET_NS: u64 = 1_000_000_000;

impl Corruption {
    /// Decodes the raw value carried in a [`Request`]; `None` for an unknown value.
    pub fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            1 => Some(Self::NotANumber),
            2 => Some(Self::OutOfRange),
            3 => Some(Self::SequenceBackwards),
            4 => Some(Self::FutureStamp),
            _ => None,
        }
    }

    /// Applies a header corruption to `header` (sequence number below `last_clean_seq`, the
    /// publisher's last uncorrupted one, or a stamp [`FUTURE_STAMP_OFFSET_NS`] ahead); returns
    /// `false`, leaving the header as it is, for a value corruption (the caller corrupts its
    /// values, which differ per message).
    pub fn corrupt_header(self, header: &mut Header, last_clean_seq: u64) -> bool {
        match self {
            Self::SequenceBackwards => header.seq = last_clean_seq.saturating_sub(1),
            Self::FutureStamp => {
                header.stamp_ns = header.stamp_ns.saturating_add(FUTURE_STAMP_OFFSET_NS)
            }
            Self::NotANumber | Self::OutOfRange => return false,
        }
        true
    }

    /// The value a value corruption puts in every field it corrupts (`None` for a header one).
    pub fn bad_value(self) -> Option<f64> {
        match self {
            Self::NotANumber => Some(f64::NAN),
            Self::OutOfRange => Some(1e9),
            Self::SequenceBackwards | Self::FutureStamp => None,
        }
    }
}

/// An operator or fault-injection request to a loop process, on the `requests` topic. The loops
/// poll it once per tick; fault-injection kinds are honoured only when the scenario enables
/// `runtime.fault_injection`, and every request is answered by an event (`FaultInjected`,
/// `SafeStopCleared` or `RequestRefused`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("wmr_rt.Request.v6")]
pub struct Request {
    /// Common header (`source`: the requesting tool, usually [`ProcessId::Supervisor`]).
    pub header: Header,
    /// The [`ProcessId`] the request is for, as `u32`.
    pub target: u32,
    /// [`RequestKind`] as `u32`.
    pub kind: u32,
    /// Loop iterations the fault lasts.
    pub ticks: u64,
    /// Extra compute time per iteration for [`RequestKind::Delay`], ns.
    pub delay_ns: u64,
    /// [`Corruption`] as `u32`, for [`RequestKind::CorruptSensor`].
    pub corruption: u32,
    /// Padding, always 0.
    pub reserved: u32,
}

/// Bytes of text a [`ParameterRequest`] or [`ParameterResponse`] carries.
pub const PARAMETER_TEXT_BYTES: usize = 2048;

/// What a [`ParameterRequest`] asks.
pub mod parameter_request {
    /// The parameters in effect (`text`: empty, or keys separated by spaces).
    pub const GET: u32 = 1;
    /// Change them (`text`: `KEY=VALUE` assignments separated by newlines, all or none).
    pub const SET: u32 = 2;
}

/// How a [`ParameterResponse`] answers.
pub mod parameter_status {
    /// The change took effect on `tick` (`parameters`: the new ones; `text`: what changed).
    pub const APPLIED: u32 = 1;
    /// Refused, nothing applied (`text`: why, naming the key, the value and the range).
    pub const REFUSED: u32 = 2;
    /// The parameters in effect (`text`: one `key = value` line each).
    pub const CURRENT: u32 = 3;
}

/// A request to the controller's parameter service (`wmr/<instance>/parameters`, request-
/// response): read or change its run-time parameters. The controller validates and prepares a
/// change outside its loop, which applies it between two ticks.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("wmr_rt.ParameterRequest.v6")]
pub struct ParameterRequest {
    /// Common header (`source`: the requesting tool).
    pub header: Header,
    /// A [`parameter_request`] value.
    pub kind: u32,
    /// Bytes of `text` used.
    pub len: u32,
    /// UTF-8 text (see [`parameter_request`]).
    pub text: [u8; PARAMETER_TEXT_BYTES],
}

/// The controller's answer to a [`ParameterRequest`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("wmr_rt.ParameterResponse.v6")]
pub struct ParameterResponse {
    /// Common header (`source`: the controller).
    pub header: Header,
    /// A [`parameter_status`] value.
    pub status: u32,
    /// Bytes of `text` used.
    pub len: u32,
    /// The first tick computed with the change (`APPLIED`); otherwise the tick of the last change
    /// this controller applied (0: none yet).
    pub tick: u64,
    /// The parameters in effect after the request.
    pub parameters: ControllerParameters,
    /// UTF-8 text (see [`parameter_status`]).
    pub text: [u8; PARAMETER_TEXT_BYTES],
}

/// `text` into a fixed text field: the bytes used (cut at a character boundary when longer).
fn write_text(field: &mut [u8; PARAMETER_TEXT_BYTES], text: &str) -> u32 {
    let mut end = text.len().min(PARAMETER_TEXT_BYTES);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    field[..end].copy_from_slice(&text.as_bytes()[..end]);
    end as u32
}

/// The text of a fixed text field (invalid UTF-8 replaced).
fn read_text(field: &[u8; PARAMETER_TEXT_BYTES], len: u32) -> String {
    let len = (len as usize).min(PARAMETER_TEXT_BYTES);
    String::from_utf8_lossy(&field[..len]).into_owned()
}

impl Default for ParameterRequest {
    fn default() -> Self {
        Self::new(Header::default(), 0, "")
    }
}

impl Default for ParameterResponse {
    fn default() -> Self {
        Self::new(Header::default(), 0, 0, ControllerParameters::default(), "")
    }
}

impl ParameterRequest {
    /// A request of `kind` with `text` (cut at [`PARAMETER_TEXT_BYTES`]).
    pub fn new(header: Header, kind: u32, text: &str) -> Self {
        let mut request = Self {
            header,
            kind,
            len: 0,
            text: [0; PARAMETER_TEXT_BYTES],
        };
        request.len = write_text(&mut request.text, text);
        request
    }

    /// Its text.
    pub fn text(&self) -> String {
        read_text(&self.text, self.len)
    }
}

impl ParameterResponse {
    /// An answer with `status`, `tick`, `parameters` and `text`.
    pub fn new(
        header: Header,
        status: u32,
        tick: u64,
        parameters: ControllerParameters,
        text: &str,
    ) -> Self {
        let mut response = Self {
            header,
            status,
            len: 0,
            tick,
            parameters,
            text: [0; PARAMETER_TEXT_BYTES],
        };
        response.len = write_text(&mut response.text, text);
        response
    }

    /// Its text.
    pub fn text(&self) -> String {
        read_text(&self.text, self.len)
    }
}
