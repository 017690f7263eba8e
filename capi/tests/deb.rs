//! The Debian package (`[package.metadata.deb]` in capi/Cargo.toml, built by
//! cargo-deb from the release build): what it holds, and the docs' C example
//! compiled with pkg-config against its files alone (extracted under a
//! scratch root; `pkg-config --define-prefix` takes the prefix from where the
//! `.pc` file lies) and run.

use std::path::Path;
use std::process::{Command, Stdio};

use crate::examples::{assert_counts_to_speed, docs_c_example, have, root};
use crate::util::{Scratch, rt_lock, skip};

fn cargo_deb() -> bool {
    let found = Command::new("cargo")
        .args(["deb", "--version"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !found {
        skip("cargo-deb not installed (`cargo install --locked cargo-deb --version 3.8.0`)");
    }
    found
}

fn dpkg_deb(args: &[&str], deb: &Path) -> String {
    let out = Command::new("dpkg-deb")
        .args(args)
        .arg(deb)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn deb_package_holds_everything_and_its_files_build_the_docs_example_works() {
    if !(cargo_deb() && have("dpkg-deb") && have("cc") && have("pkg-config")) {
        return;
    }
    if !crate::util::bin().exists() {
        skip("the server binary is not built (`cargo build --release`)");
        return;
    }
    // Packing ~190 MB loads a core for a while: not beside a test's processes.
    let _rt = rt_lock();
    let dir = Scratch::new("capi-deb");
    let out = Command::new("cargo")
        // --fast: a lighter compression (the package holds ~190 MB unstripped).
        .args([
            "deb",
            "-p",
            "encoder-estimator-c",
            "--no-build",
            "--fast",
            "--output",
        ])
        .arg(dir.path("encoder-estimator.deb"))
        .current_dir(root())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let deb = dir.path("encoder-estimator.deb");
    let listing = dpkg_deb(&["--contents"], &deb);
    for file in [
        "./usr/bin/encoder-estimator",
        "./usr/lib/libencoder_estimator.so",
        "./usr/lib/libencoder_estimator.a",
        "./usr/include/encoder_estimator.h",
        "./usr/include/encoder_estimator.hpp",
        "./usr/lib/pkgconfig/encoder-estimator.pc",
        "./lib/systemd/system/encoder-estimator@.service",
        "./usr/share/doc/encoder-estimator/examples/c/publisher.c",
        "./usr/share/doc/encoder-estimator/examples/c/subscriber.c",
        "./usr/share/doc/encoder-estimator/examples/cpp/speed_loop.cpp",
    ] {
        assert!(
            listing.contains(file),
            "{file} not in the package:\n{listing}"
        );
    }
    let fields = dpkg_deb(&["--field"], &deb);
    assert!(fields.contains("Package: encoder-estimator\n"), "{fields}");
    assert!(
        fields.contains(&format!("Version: {}", env!("CARGO_PKG_VERSION"))),
        "{fields}"
    );
    assert!(fields.contains("libc6"), "Depends: {fields}");
    // Its files alone: the docs' example through pkg-config, then run.
    let unpacked = dir.path("root");
    let status = Command::new("dpkg-deb")
        .arg("-x")
        .arg(&deb)
        .arg(&unpacked)
        .status()
        .unwrap();
    assert!(status.success());
    let usr = unpacked.join("usr");
    let flags = Command::new("pkg-config")
        .args(["--define-prefix", "--cflags", "--libs", "encoder-estimator"])
        .env("PKG_CONFIG_PATH", usr.join("lib/pkgconfig"))
        .env_remove("PKG_CONFIG_LIBDIR")
        .output()
        .unwrap();
    assert!(
        flags.status.success(),
        "{}",
        String::from_utf8_lossy(&flags.stderr)
    );
    let flags = String::from_utf8(flags.stdout).unwrap();
    assert!(
        flags.contains(&format!("-I{}", usr.join("include").display())),
        "{flags}"
    );
    let source = dir.path("counts.c");
    std::fs::write(&source, docs_c_example()).unwrap();
    let exe = dir.path("counts");
    let built = Command::new("cc")
        .arg(&source)
        .arg("-o")
        .arg(&exe)
        .args(flags.split_whitespace())
        .arg("-lm")
        .output()
        .unwrap();
    assert!(
        built.status.success(),
        "{}",
        String::from_utf8_lossy(&built.stderr)
    );
    let mut run = Command::new(&exe);
    run.env("LD_LIBRARY_PATH", usr.join("lib"));
    assert_counts_to_speed(run);
    // The packaged server runs.
    let version = Command::new(usr.join("bin/encoder-estimator"))
        .arg("--version")
        .output()
        .unwrap();
    assert!(version.status.success());
}
