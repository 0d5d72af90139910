//! With the `tch` feature the binary links the libtorch shared libraries of an installed
//! PyTorch (or of `$LIBTORCH`). This records their directory as the binary's run path, so
//! `commonfate` starts without `LD_LIBRARY_PATH`. Without the feature it does nothing.

use std::path::PathBuf;
use std::process::Command;

fn libtorch_lib_dir() -> Option<PathBuf> {
    if let Ok(dir) = std::env::var("LIBTORCH") {
        return Some(PathBuf::from(dir).join("lib"));
    }
    let python = std::env::var("PYTHON_SYS_EXECUTABLE").unwrap_or_else(|_| "python3".into());
    let out = Command::new(python)
        .args([
            "-c",
            "import os, torch; print(os.path.join(os.path.dirname(torch.__file__), 'lib'))",
        ])
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| PathBuf::from(String::from_utf8_lossy(&out.stdout).trim()))
}

fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    println!("cargo:rerun-if-env-changed=PYTHON_SYS_EXECUTABLE");
    if std::env::var_os("CARGO_FEATURE_TCH").is_none() {
        return;
    }
    match libtorch_lib_dir() {
        Some(dir) if dir.is_dir() => {
            println!("cargo:rustc-link-arg-bins=-Wl,-rpath,{}", dir.display());
        }
        _ => println!(
            "cargo:warning=libtorch's directory not found: run commonfate with LD_LIBRARY_PATH \
             set to it"
        ),
    }
}
