//! Progress for long commands whose stderr may not be a terminal (`nohup`, CI, a pipe to a
//! log): indicatif draws nothing then, so [`say`] also writes the message as a log line —
//! every change of stage (the text before the first `:`, or without one before the first
//! digit), and otherwise at most one line per 15 seconds.

use std::sync::Mutex;
use std::time::{Duration, Instant};

use indicatif::ProgressBar;

static LAST: Mutex<Option<(Instant, String)>> = Mutex::new(None);

/// Sets `bar`'s message; when the bar is hidden, logs it as described in the module docs.
pub fn say(bar: &ProgressBar, msg: impl Into<String>) {
    let msg = msg.into();
    if bar.is_hidden() {
        let stage = stage_of(&msg);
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

/// The part of a progress message that names its stage.
fn stage_of(msg: &str) -> String {
    match msg.split_once(':') {
        Some((stage, _)) => stage.to_string(),
        None => msg.chars().take_while(|c| !c.is_ascii_digit()).collect(),
    }
}

/// Prints `line` above `bar`, or on stderr when the bar is hidden.
pub fn println(bar: &ProgressBar, line: impl AsRef<str>) {
    if bar.is_hidden() {
        eprintln!("{}", line.as_ref());
    } else {
        bar.println(line);
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn counters_do_not_make_a_new_stage() {
        use super::stage_of;
        assert_eq!(
            stage_of("recording passive pairs 12/200"),
            stage_of("recording passive pairs 199/200")
        );
        assert_eq!(
            stage_of("stage 2: interaction 50/1000"),
            stage_of("stage 2: interaction 900/1000")
        );
        assert_ne!(
            stage_of("stage 2: evaluating"),
            stage_of("stage 3: interaction 50/4000")
        );
        assert_ne!(
            stage_of("bottom-up proposals on both splits"),
            stage_of("rendering the test and validation splits")
        );
    }
}
