//! Progress of long commands on a terminal: a bar on stderr with frames, keyframes, Gaussians,
//! rate and ETA, then the final adjustment's steps. Nothing is drawn when stderr is not a
//! terminal or `--json` was asked for, so pipes and logs stay machine-readable.
//!
//! Log lines (`tracing`, also on stderr) would tear a bar that is being redrawn: while one is
//! shown they are written above it ([`LogWriter`]).

use std::io::Write;
use std::sync::Mutex;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// The bar being shown, if any, so that log lines can be written around it.
static ACTIVE: Mutex<Option<ProgressBar>> = Mutex::new(None);

/// A terminal progress bar for `geogs run`, `replay`, `stream`, `demo` and `fit` (drawn only on
/// a terminal).
pub struct TerminalProgress {
    bar: Option<ProgressBar>,
}

impl TerminalProgress {
    /// A bar on stderr named `what`, unless `json` was asked for or stderr is not a terminal.
    pub fn unless(json: bool, what: &str) -> Self {
        let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
        Self::new(what, !json && tty)
    }

    fn new(what: &str, shown: bool) -> Self {
        if !shown {
            return Self { bar: None };
        }
        let bar = ProgressBar::with_draw_target(None, ProgressDrawTarget::stderr());
        bar.set_style(frame_style());
        bar.set_prefix(what.to_string());
        *ACTIVE.lock().unwrap() = Some(bar.clone());
        Self { bar: Some(bar) }
    }
}

fn frame_style() -> ProgressStyle {
    ProgressStyle::with_template(
        "{prefix} [{elapsed_precise}] {bar:30} {pos}/{len} frames  {msg}  {per_sec}  ETA {eta}",
    )
    .expect("valid template")
}

impl geogs::run::Progress for TerminalProgress {
    fn started(&self, total: Option<usize>) {
        if let (Some(bar), Some(n)) = (&self.bar, total) {
            bar.set_length(n as u64);
        }
    }

    fn frame(&self, index: usize, total: Option<usize>, keyframes: usize, gaussians: usize) {
        let Some(bar) = &self.bar else { return };
        if let Some(n) = total {
            bar.set_length(n as u64);
        }
        bar.set_position(index as u64 + 1);
        bar.set_message(format!("{keyframes} keyframes, {gaussians} Gaussians"));
    }

    fn final_step(&self, done: usize, total: usize) {
        self.steps(done, total, "final steps");
    }

    fn evaluating(&self) {
        self.waiting("rendering, evaluating, writing outputs");
    }
}

impl TerminalProgress {
    /// Optimisation steps: `done` of `total` (the bar switches to counting `what` at the first).
    pub fn steps(&self, done: usize, total: usize, what: &str) {
        let Some(bar) = &self.bar else { return };
        if done <= 1 {
            let template = format!(
                "{{prefix}} [{{elapsed_precise}}] {{bar:30}} {{pos}}/{{len}} {what}  {{per_sec}}  ETA {{eta}}"
            );
            bar.set_style(ProgressStyle::with_template(&template).expect("valid template"));
            bar.reset_eta();
            bar.set_length(total as u64);
        }
        bar.set_position(done as u64);
    }

    /// A streamed frame's result (`stream`, `demo`): `keyframes` counts the keyframes so far.
    pub fn stream_result(
        &self,
        r: &geogs::service::proto::FrameResult,
        total: usize,
        keyframes: &mut usize,
    ) {
        *keyframes += usize::from(r.keyframe);
        use geogs::run::Progress;
        self.frame(
            r.sequence as usize,
            Some(total),
            *keyframes,
            r.gaussians as usize,
        );
    }

    /// A phase with nothing to count: a spinner with `what` (e.g. a server's final adjustment).
    pub fn waiting(&self, what: &str) {
        if let Some(bar) = &self.bar {
            bar.set_style(
                ProgressStyle::with_template("{prefix} [{elapsed_precise}] {spinner} {msg}")
                    .expect("valid template"),
            );
            bar.set_message(what.to_string());
            bar.enable_steady_tick(std::time::Duration::from_millis(200));
        }
    }

    /// Prints `line` on stdout, above the bar while one is shown.
    pub fn println(&self, line: &str) {
        match &self.bar {
            Some(bar) => bar.suspend(|| println!("{line}")),
            None => println!("{line}"),
        }
    }

    /// Prints `line` on stderr, above the bar while one is shown.
    pub fn eprintln(&self, line: &str) {
        match &self.bar {
            Some(bar) => bar.suspend(|| eprintln!("{line}")),
            None => eprintln!("{line}"),
        }
    }
}

impl Drop for TerminalProgress {
    fn drop(&mut self) {
        if let Some(bar) = self.bar.take() {
            *ACTIVE.lock().unwrap() = None;
            bar.finish_and_clear();
        }
    }
}

/// The log writer of the binary: stderr, above the progress bar while one is shown. Each
/// write is one formatted event (tracing-subscriber formats an event whole, then writes it);
/// [`one_line`] keeps it one line whatever text it carries.
pub struct LogWriter {
    /// Terminal colours are the formatter's own (`--log-format text` on a terminal); without
    /// them every ESC byte in an event came from its text and is escaped.
    pub ansi: bool,
}

/// `event` with every line break but its last, and every other control character, written as
/// an escape (`\n`, `\r`, `\u{1b}`): the backstop for text that reaches a log line without
/// [`geogs::service::session::echo`] (a library's error message, say), so that no client text
/// can start a line of its own. ESC stays when `ansi` (the formatter's colours) is on.
pub fn one_line(event: &[u8], ansi: bool) -> std::borrow::Cow<'_, [u8]> {
    let body = event.strip_suffix(b"\n").unwrap_or(event);
    let bad = |b: u8| (b < 0x20 && b != b'\t' && !(ansi && b == 0x1b)) || b == 0x7f;
    if !body.iter().any(|&b| bad(b)) {
        return std::borrow::Cow::Borrowed(event);
    }
    let mut out = Vec::with_capacity(event.len() + 16);
    for &b in body {
        match b {
            b'\n' => out.extend_from_slice(b"\\n"),
            b'\r' => out.extend_from_slice(b"\\r"),
            b if bad(b) => out.extend_from_slice(format!("\\u{{{b:x}}}").as_bytes()),
            b => out.push(b),
        }
    }
    if body.len() < event.len() {
        out.push(b'\n');
    }
    std::borrow::Cow::Owned(out)
}

impl Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let line = one_line(buf, self.ansi);
        let active = ACTIVE.lock().unwrap().clone();
        match active {
            Some(bar) => bar.suspend(|| std::io::stderr().write_all(&line))?,
            None => std::io::stderr().write_all(&line)?,
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for LogWriter {
    type Writer = LogWriter;

    fn make_writer(&'a self) -> Self::Writer {
        LogWriter { ansi: self.ansi }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use geogs::run::Progress;

    /// A forged line (issue 36: `GET /v1/sessions/x%0A2026-… ERROR geogs: FORGED-LINE`) stays
    /// inside the event that carried it; the event's own newline and the formatter's colours
    /// stay.
    #[test]
    fn log_events_stay_one_line() {
        let event = b"WARN refused session=x\n2026-01-01T00:00:00Z ERROR geogs: FORGED\r\x1b[31m\n";
        let plain = one_line(event, false);
        assert_eq!(
            std::str::from_utf8(&plain).unwrap(),
            "WARN refused session=x\\n2026-01-01T00:00:00Z ERROR geogs: FORGED\\r\\u{1b}[31m\n"
        );
        assert_eq!(plain.iter().filter(|&&b| b == b'\n').count(), 1);
        let coloured = one_line(event, true);
        assert!(coloured.contains(&0x1b) && coloured.iter().filter(|&&b| b == b'\n').count() == 1);
        let fine = b"INFO session created name=\"a\tb\"\n";
        assert!(matches!(
            one_line(fine, false),
            std::borrow::Cow::Borrowed(_)
        ));
    }

    /// Without a terminal (or with --json) nothing is drawn and nothing is registered for the
    /// log writer; a shown bar follows frames, then the final steps, and unregisters on drop.
    #[test]
    fn bar_follows_the_run_and_is_shown_only_when_asked() {
        let quiet = TerminalProgress::new("run", false);
        quiet.frame(0, Some(10), 1, 0);
        assert!(quiet.bar.is_none() && ACTIVE.lock().unwrap().is_none());

        let shown = TerminalProgress::new("run", true);
        shown.started(Some(10));
        assert_eq!(shown.bar.as_ref().unwrap().length(), Some(10));
        shown.frame(4, Some(10), 2, 300);
        let bar = shown.bar.clone().unwrap();
        assert_eq!((bar.position(), bar.length()), (5, Some(10)));
        assert_eq!(bar.message(), "2 keyframes, 300 Gaussians");
        shown.println("a line above the bar");
        shown.final_step(1, 500);
        shown.final_step(250, 500);
        assert_eq!((bar.position(), bar.length()), (250, Some(500)));
        assert!(ACTIVE.lock().unwrap().is_some());
        shown.waiting("closing");
        assert_eq!(bar.message(), "closing");
        let mut w = LogWriter { ansi: false };
        assert_eq!(w.write(b"").unwrap(), 0);
        drop(shown);
        assert!(ACTIVE.lock().unwrap().is_none() && bar.is_finished());
    }
}
