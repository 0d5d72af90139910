//! Progress for long commands whose stderr may not be a terminal (`nohup`, CI, a pipe to a
//! log): indicatif draws nothing then, so [`say`] also writes the message as a log line —
//! every change of stage (the text before the first `:`), and otherwise at most one line per
//! 15 seconds.

use std::sync::Mutex;
use std::time::{Duration, Instant};

use indicatif::ProgressBar;

static LAST: Mutex<Option<(Instant, String)>> = Mutex::new(None);

/// Sets `bar`'s message; when the bar is hidden, logs it as described in the module docs.
pub fn say(bar: &ProgressBar, msg: impl Into<String>) {
    let msg = msg.into();
    if bar.is_hidden() {
        let stage = msg.split(':').next().unwrap_or("").to_string();
        let mut last = LAST.lock().unwrap_or_else(|e| e.into_inner());
        let due = match &*last {
            None => true,
            Some((at, prev)) => *prev != stage || at.elapsed() >= Duration::from_secs(15),
        };
        if due {
            eprintln!("[{:>6.0} s] {msg}", bar.elapsed().as_secs_f64());
            *last = Some((Instant::now(), stage));
        }
    }
    bar.set_message(msg);
}

/// Prints `line` above `bar`, or on stderr when the bar is hidden.
pub fn println(bar: &ProgressBar, line: impl AsRef<str>) {
    if bar.is_hidden() {
        eprintln!("{}", line.as_ref());
    } else {
        bar.println(line);
    }
}
