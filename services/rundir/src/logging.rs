//! Logs through tracing, on stderr, in a form both people and journald read: each line names the
//! process (`wmr-plant: INFO ...`: children of `wmr-stack` share its stderr, so journald would
//! otherwise attribute their lines to the stack), colours only on a terminal, and under systemd
//! (`JOURNAL_STREAM` set) no timestamp of its own (journald stamps every line) and a `<N>` syslog
//! priority prefix, so that `journalctl -p warning` filters by the level.

use std::io::IsTerminal;

use tracing::{Event, Level, Subscriber};
use tracing_subscriber::fmt::format::{DefaultFields, Format, Full, Writer};
use tracing_subscriber::fmt::time::SystemTime;
use tracing_subscriber::fmt::{FmtContext, FormatEvent, FormatFields};
use tracing_subscriber::registry::LookupSpan;

/// The syslog priority journald maps a level to (`<3>` error ... `<7>` debug and trace).
pub fn syslog_priority(level: &Level) -> u8 {
    match *level {
        Level::ERROR => 3,
        Level::WARN => 4,
        Level::INFO => 6,
        Level::DEBUG | Level::TRACE => 7,
    }
}

/// The line format: `[<N>]wmr-<process>: ` then tracing's own.
struct ProcessLines<T> {
    process: String,
    journald: bool,
    inner: Format<Full, T>,
}

impl<S, N, T> FormatEvent<S, N> for ProcessLines<T>
where
    S: Subscriber + for<'a> LookupSpan<'a>,
    N: for<'a> FormatFields<'a> + 'static,
    Format<Full, T>: FormatEvent<S, N>,
{
    fn format_event(
        &self,
        ctx: &FmtContext<'_, S, N>,
        mut writer: Writer<'_>,
        event: &Event<'_>,
    ) -> std::fmt::Result {
        if self.journald {
            write!(writer, "<{}>", syslog_priority(event.metadata().level()))?;
        }
        write!(writer, "{}: ", self.process)?;
        self.inner.format_event(ctx, writer, event)
    }
}

/// Where the lines go, decided from the environment: journald (`JOURNAL_STREAM`), a terminal, or a
/// plain file or pipe.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogTarget {
    /// systemd's journal: priority prefixes, no timestamps, no colours.
    Journald,
    /// A terminal: timestamps and colours.
    Terminal,
    /// A file or a pipe: timestamps, no colours.
    Plain,
}

impl LogTarget {
    /// The target of this process's stderr.
    pub fn detect() -> Self {
        if std::env::var_os("JOURNAL_STREAM").is_some() {
            Self::Journald
        } else if std::io::stderr().is_terminal() {
            Self::Terminal
        } else {
            Self::Plain
        }
    }
}

/// The filter without `WMR_LOG`: `info`, Zenoh's crates (the fleet tools) at `warn` (their
/// `info` lines are a session's set-up, not the tool's news), and none of Zenoh's link
/// establishment lines nor its start-up warning (a refused login is an ERROR of several lines
/// of Zenoh's internals and a "scouting delay elapsed" warning; the fleet tools say it in one
/// line of their own: `WMR_LOG=zenoh_transport=debug,zenoh=debug` shows them).
pub const DEFAULT_LOG_FILTER: &str = "info,zenoh=warn,zenoh::net::runtime::orchestrator=error,\
zenoh_transport=warn,\
zenoh_transport::unicast::establishment=off,zenoh_link_tcp=warn,zenoh_config=warn,\
zenoh_runtime=warn,zenoh_util=warn,zenoh_plugin_trait=warn";

/// A tracing layer a process adds beside its log lines, with its own filter (it sees what its
/// filter lets through, whatever the log filter: the fleet bridge watches Zenoh's refused logins
/// at debug level while the log shows none of them).
pub type ExtraLayer =
    Box<dyn tracing_subscriber::Layer<tracing_subscriber::Registry> + Send + Sync>;

/// Starts tracing for `process` (`plant`, `controller`, ...; lines say `wmr-<process>`). The
/// filter is `log` (tracing env-filter syntax, from `--log`), else the `WMR_LOG` environment
/// variable, else [`DEFAULT_LOG_FILTER`]; an invalid filter is reported and the default used.
pub fn init_logging(log: Option<&str>, process: &str) {
    init_logging_with(log, process, None);
}

/// [`init_logging`] with an `extra` layer beside the log lines (filtered by itself).
pub fn init_logging_with(log: Option<&str>, process: &str, extra: Option<ExtraLayer>) {
    use tracing_subscriber::Layer;
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    let requested = log
        .map(str::to_owned)
        .or_else(|| std::env::var("WMR_LOG").ok());
    let (filter, invalid) = match requested
        .as_deref()
        .map(tracing_subscriber::EnvFilter::try_new)
    {
        None => (tracing_subscriber::EnvFilter::new(DEFAULT_LOG_FILTER), None),
        Some(Ok(filter)) => (filter, None),
        Some(Err(error)) => (
            tracing_subscriber::EnvFilter::new(DEFAULT_LOG_FILTER),
            Some(error.to_string()),
        ),
    };
    let target = LogTarget::detect();
    let lines = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_ansi(target == LogTarget::Terminal)
        .fmt_fields(DefaultFields::new());
    let name = format!("wmr-{process}");
    let lines: ExtraLayer = if target == LogTarget::Journald {
        lines
            .event_format(ProcessLines {
                process: name,
                journald: true,
                inner: Format::<Full, SystemTime>::default()
                    .without_time()
                    .with_target(false)
                    .with_ansi(false),
            })
            .with_filter(filter)
            .boxed()
    } else {
        lines
            .event_format(ProcessLines {
                process: name,
                journald: false,
                inner: Format::<Full, SystemTime>::default()
                    .with_target(false)
                    .with_ansi(target == LogTarget::Terminal),
            })
            .with_filter(filter)
            .boxed()
    };
    let mut layers = vec![lines];
    layers.extend(extra);
    let installed = tracing_subscriber::registry().with(layers).try_init();
    if installed.is_ok()
        && let Some(error) = invalid
    {
        tracing::warn!(
            "log filter `{}` is not valid ({error}): logging at info",
            requested.unwrap_or_default()
        );
    }
    tracing::debug!(process, ?target, "logging started");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_map_to_syslog_priorities() {
        assert_eq!(syslog_priority(&Level::ERROR), 3);
        assert_eq!(syslog_priority(&Level::WARN), 4);
        assert_eq!(syslog_priority(&Level::INFO), 6);
        assert_eq!(syslog_priority(&Level::TRACE), 7);
    }
}
