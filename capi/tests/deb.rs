//! The Debian package (`[package.metadata.deb]` in capi/Cargo.toml, built by
//! cargo-deb from the release build, as docs/c-api.md says): what it holds,
//! that its binaries and libraries are stripped (their symbols in the
//! -dbgsym .ddeb), that its Depends covers what dpkg-shlibdeps says the
//! server and the library need and leaves LinuxCNC to the component's
//! Suggests, that the package's systemd drop-in is the unit's ExecStart at
//! /usr/bin, and the docs' C example compiled with pkg-config against its
//! files alone (extracted under a scratch root; `pkg-config --define-prefix`
//! takes the prefix from where the `.pc` file lies) and run. `.ci/deb-install`
//! installs it for real.

use std::path::{Path, PathBuf};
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

/// stdout of a command that must succeed.
fn run(command: &mut Command) -> String {
    let out = command.output().unwrap();
    assert!(
        out.status.success(),
        "{command:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn dpkg_deb(args: &[&str], deb: &Path) -> String {
    run(Command::new("dpkg-deb").args(args).arg(deb))
}

/// The release build's directory, which cargo-deb packs whatever profile
/// the tests were built with.
fn release_dir() -> PathBuf {
    Path::new(env!("EE_PROFILE_DIR"))
        .parent()
        .expect("<target>/<profile>")
        .join("release")
}

/// The value of a control field (`Depends`), split at its commas.
fn field(fields: &str, name: &str) -> Vec<String> {
    fields
        .lines()
        .find_map(|l| l.strip_prefix(&format!("{name}: ")))
        .unwrap_or_else(|| panic!("no {name} in\n{fields}"))
        .split(',')
        .map(|d| d.trim().to_owned())
        .collect()
}

/// What dpkg-shlibdeps says a binary needs (libgcc left out, as cargo-deb does).
fn shlibdeps(binary: &Path, scratch: &Path) -> Vec<String> {
    // It wants a debian/control in its working directory; any will do.
    std::fs::create_dir_all(scratch.join("debian")).unwrap();
    std::fs::write(scratch.join("debian/control"), "").unwrap();
    let out = run(Command::new("dpkg-shlibdeps")
        .args(["-O", "-xlibgcc"])
        .arg(binary)
        .current_dir(scratch));
    out.lines()
        .find_map(|l| l.strip_prefix("shlibs:Depends="))
        .unwrap_or_else(|| panic!("dpkg-shlibdeps: {out}"))
        .split(',')
        .map(|d| d.trim().to_owned())
        .filter(|d| !d.starts_with("libgcc"))
        .collect()
}

/// The ELF sections that hold debug information, in a binary or each member
/// of a static library.
fn debug_sections(file: &Path) -> usize {
    run(Command::new("readelf").args(["-S", "-W"]).arg(file))
        .lines()
        .filter(|l| l.contains(".debug_info") || l.contains(".debug_line"))
        .count()
}

fn exec_start(unit: &str) -> &str {
    unit.lines()
        .find(|l| l.starts_with("ExecStart=") && l.len() > "ExecStart=".len())
        .expect("an ExecStart= with a command")
}

#[test]
fn deb_package_holds_everything_stripped_and_its_files_build_the_docs_example_works() {
    if !(cargo_deb()
        && have("dpkg-deb")
        && have("dpkg-shlibdeps")
        && have("cc")
        && have("pkg-config")
        && have("strip")
        && have("readelf"))
    {
        return;
    }
    let release = release_dir();
    for (file, build) in [
        ("encoder-estimator", "cargo build --release"),
        (
            "libencoder_estimator.so",
            "cargo build --release -p encoder-estimator-c",
        ),
        (
            "encoder-estimator-hal",
            "cargo build --release -p encoder-estimator-hal, which needs linuxcnc-uspace-dev",
        ),
    ] {
        if !release.join(file).exists() {
            skip(&format!(
                "{file} is not built, and the package holds it (`{build}`)"
            ));
            return;
        }
    }
    // Packing loads a core for a while: not beside a test's processes.
    let _rt = rt_lock();
    // The recipe's stripped copy of the static library (cargo-deb strips
    // only executables and shared libraries).
    run(Command::new("strip")
        .args(["--strip-debug", "--enable-deterministic-archives", "-o"])
        .arg(release.join("libencoder_estimator.stripped.a"))
        .arg(release.join("libencoder_estimator.a")));
    let dir = Scratch::new("capi-deb");
    let deb = dir.path("encoder-estimator.deb");
    // --fast: a lighter compression (about 20 s instead of 94 s here, most of it
    // the .ddeb's ~90 MB of debug symbols).
    run(Command::new("cargo")
        .args([
            "deb",
            "-p",
            "encoder-estimator-c",
            "--no-build",
            "--fast",
            "--output",
        ])
        .arg(&deb)
        .current_dir(root()));
    let listing = dpkg_deb(&["--contents"], &deb);
    for file in [
        "./usr/bin/encoder-estimator",
        "./usr/bin/encoder-estimator-hal",
        "./usr/lib/libencoder_estimator.so",
        "./usr/lib/libencoder_estimator.a",
        "./usr/include/encoder_estimator.h",
        "./usr/include/encoder_estimator.hpp",
        "./usr/lib/pkgconfig/encoder-estimator.pc",
        "./lib/systemd/system/encoder-estimator@.service",
        "./lib/systemd/system/encoder-estimator@.service.d/10-usr-bin.conf",
        "./usr/share/doc/encoder-estimator/examples/c/publisher.c",
        "./usr/share/doc/encoder-estimator/examples/c/subscriber.c",
        "./usr/share/doc/encoder-estimator/examples/cpp/speed_loop.cpp",
        "./usr/share/doc/encoder-estimator/examples/linuxcnc/sim-spindle.hal",
        "./usr/share/doc/encoder-estimator/examples/linuxcnc/hostmot2-spindle.hal",
        "./usr/share/doc/encoder-estimator/examples/linuxcnc/compare.hal",
        "./usr/share/doc/encoder-estimator/examples/linuxcnc/compare.toml",
        "./usr/share/doc/encoder-estimator/examples/linuxcnc/compare.py",
        "./usr/share/doc/encoder-estimator/examples/linuxcnc/edge_age.comp",
        "./usr/share/doc/encoder-estimator/examples/linuxcnc/sim-spindle-rt.hal",
        "./usr/share/doc/encoder-estimator/examples/linuxcnc/compare-rt.hal",
        "./usr/share/doc/encoder-estimator/examples/linuxcnc/step-time-rt.hal",
        "./usr/share/doc/encoder-estimator/examples/linuxcnc/encoder_estimator.comp",
        "./usr/share/doc/encoder-estimator/examples/linuxcnc/build-rt.sh",
        "./usr/share/doc/encoder-estimator/c-api.md",
        "./usr/share/doc/encoder-estimator/linuxcnc.md",
        "./usr/share/doc/encoder-estimator/deploy.md",
    ] {
        assert!(
            listing.lines().any(|l| l.ends_with(&format!(" {file}"))),
            "{file} not in the package:\n{listing}"
        );
    }
    let fields = dpkg_deb(&["--field"], &deb);
    assert!(fields.contains("Package: encoder-estimator\n"), "{fields}");
    assert!(
        fields.contains(&format!("Version: {}", env!("CARGO_PKG_VERSION"))),
        "{fields}"
    );
    let unpacked = dir.path("root");
    run(Command::new("dpkg-deb").arg("-x").arg(&deb).arg(&unpacked));
    let usr = unpacked.join("usr");

    // Stripped: no debug sections left (the build's own files have them)...
    for (packaged, built) in [
        ("bin/encoder-estimator", "encoder-estimator"),
        ("bin/encoder-estimator-hal", "encoder-estimator-hal"),
        ("lib/libencoder_estimator.so", "libencoder_estimator.so"),
        ("lib/libencoder_estimator.a", "libencoder_estimator.a"),
    ] {
        assert!(debug_sections(&release.join(built)) > 0, "{built}");
        assert_eq!(debug_sections(&usr.join(packaged)), 0, "{packaged}");
    }
    // ... and the executables' and the .so's symbols in the .ddeb beside it,
    // by build id (/usr/lib/debug/.build-id/xx/yyyy.debug).
    let ddeb = dir.path("encoder-estimator.ddeb");
    let symbols = dpkg_deb(&["--contents"], &ddeb);
    for packaged in [
        "bin/encoder-estimator",
        "bin/encoder-estimator-hal",
        "lib/libencoder_estimator.so",
    ] {
        let notes = run(Command::new("readelf").arg("-n").arg(usr.join(packaged)));
        let id = notes
            .lines()
            .find_map(|l| l.trim().strip_prefix("Build ID: "))
            .unwrap_or_else(|| panic!("{packaged} has no build id"));
        let debug = format!("./usr/lib/debug/.build-id/{}/{}.debug", &id[..2], &id[2..]);
        assert!(symbols.contains(&debug), "{debug} not in\n{symbols}");
    }
    let size = std::fs::metadata(&deb).unwrap().len();
    eprintln!(
        "package {size} bytes (--fast), Installed-Size {} KiB; Depends: {}",
        field(&fields, "Installed-Size")[0],
        field(&fields, "Depends").join(", ")
    );

    // Depends is written out (not cargo-deb's $auto, which would make every
    // install depend on LinuxCNC): it must still hold what the server and the
    // library need, and LinuxCNC only the component's Suggests.
    let depends = field(&fields, "Depends");
    let suggests = field(&fields, "Suggests");
    for binary in ["bin/encoder-estimator", "lib/libencoder_estimator.so"] {
        for dep in shlibdeps(&usr.join(binary), &dir.path("shlibdeps")) {
            assert!(
                depends.contains(&dep),
                "{binary} needs {dep}, which capi/Cargo.toml's depends lacks: {depends:?}"
            );
        }
    }
    let package_name = |d: &str| d.split_whitespace().next().unwrap_or(d).to_owned();
    let suggested: Vec<String> = suggests.iter().map(|d| package_name(d)).collect();
    let for_the_component: Vec<String> = shlibdeps(
        &usr.join("bin/encoder-estimator-hal"),
        &dir.path("shlibdeps"),
    )
    .into_iter()
    .filter(|d| !depends.contains(d))
    .collect();
    assert!(
        !for_the_component.is_empty(),
        "the component links LinuxCNC's library"
    );
    for dep in for_the_component {
        assert!(
            suggested.contains(&package_name(&dep)),
            "the component needs {dep}: not in Suggests {suggests:?}"
        );
    }
    assert!(
        !depends.iter().any(|d| d.contains("linuxcnc")),
        "{depends:?}"
    );

    // The package's drop-in runs the unit's own command line from /usr/bin.
    let unit =
        std::fs::read_to_string(unpacked.join("lib/systemd/system/encoder-estimator@.service"))
            .unwrap();
    let drop_in = std::fs::read_to_string(
        unpacked.join("lib/systemd/system/encoder-estimator@.service.d/10-usr-bin.conf"),
    )
    .unwrap();
    assert!(drop_in.lines().any(|l| l == "ExecStart="), "{drop_in}");
    let ours = exec_start(&unit);
    assert!(ours.starts_with("ExecStart=/usr/local/bin/encoder-estimator "));
    assert_eq!(
        exec_start(&drop_in),
        ours.replace("/usr/local/bin/", "/usr/bin/"),
        "the drop-in's ExecStart is the unit's with /usr/bin"
    );

    // Its files alone: the docs' example through pkg-config, then run.
    let flags = run(Command::new("pkg-config")
        .args(["--define-prefix", "--cflags", "--libs", "encoder-estimator"])
        .env("PKG_CONFIG_PATH", usr.join("lib/pkgconfig"))
        .env_remove("PKG_CONFIG_LIBDIR"));
    assert!(
        flags.contains(&format!("-I{}", usr.join("include").display())),
        "{flags}"
    );
    let source = dir.path("counts.c");
    std::fs::write(&source, docs_c_example()).unwrap();
    let exe = dir.path("counts");
    run(Command::new("cc")
        .arg(&source)
        .arg("-o")
        .arg(&exe)
        .args(flags.split_whitespace())
        .arg("-lm"));
    let mut counts = Command::new(&exe);
    counts.env("LD_LIBRARY_PATH", usr.join("lib"));
    assert_counts_to_speed(counts);
    // The packaged server and component run.
    let version = run(Command::new(usr.join("bin/encoder-estimator")).arg("--version"));
    assert!(version.contains(env!("CARGO_PKG_VERSION")), "{version}");
    let help = run(Command::new(usr.join("bin/encoder-estimator-hal")).arg("--help"));
    assert!(help.contains("--serve"), "{help}");
}
