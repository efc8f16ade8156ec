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

impl geogs::slam::run::Progress for TerminalProgress {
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
        use geogs::slam::run::Progress;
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

/// The log writer of the binary: stderr, above the progress bar while one is shown.
pub struct LogWriter;

impl Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let active = ACTIVE.lock().unwrap().clone();
        match active {
            Some(bar) => bar.suspend(|| std::io::stderr().write_all(buf))?,
            None => std::io::stderr().write_all(buf)?,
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
        LogWriter
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use geogs::slam::run::Progress;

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
        let mut w = LogWriter;
        assert_eq!(w.write(b"").unwrap(), 0);
        drop(shown);
        assert!(ACTIVE.lock().unwrap().is_none() && bar.is_finished());
    }
}
