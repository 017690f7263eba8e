//! What `evaluate` and `evaluate --replay` both use: the drive of
//! `--counts-per-rev`, `--omega-max-rpm` and `--accel-max`, the checks of the
//! `--plot` and `--csv` files, and the CSV writer. Apart from both commands'
//! files, so that neither imports the other's.

use crate::cli;
use anyhow::{Result, bail};
use core::f64::consts::TAU;
use encoder_estimator::filter::AxisConfig;
use std::io::{BufWriter, Write};
use std::path::Path;

/// The encoder and the drive's limits (`--counts-per-rev`, `--omega-max-rpm`,
/// `--accel-max`), checked, at a sampling period of `period_s`: the simulated
/// axis, or each recorded axis of a replay.
pub(crate) fn drive(args: &cli::EvaluateArgs, period_s: f64) -> Result<AxisConfig> {
    if args.counts_per_rev == 0 {
        bail!("--counts-per-rev must be at least 1, got 0");
    }
    if !(args.omega_max_rpm.is_finite() && args.omega_max_rpm > 0.0) {
        bail!(
            "--omega-max-rpm must be a finite number > 0, got {}",
            args.omega_max_rpm
        );
    }
    if !(args.accel_max.is_finite() && args.accel_max > 0.0) {
        bail!(
            "--accel-max must be a finite number > 0, got {}",
            args.accel_max
        );
    }
    Ok(AxisConfig {
        counts_per_rev: args.counts_per_rev,
        period_s,
        omega_max: args.omega_max_rpm * TAU / 60.0,
        accel_max: args.accel_max,
    })
}

/// The image formats `--plot` writes, by file extension (any case): those
/// plotters' bitmap backend encodes in this build (its `image` crate has the
/// png, jpeg and bmp encoders).
const PLOT_EXTENSIONS: [&str; 4] = ["png", "jpg", "jpeg", "bmp"];

/// `--plot` and `--csv FILE` checked before the run: a format the plot can be
/// written in, two different files, neither the `--replay` recording, both
/// writable.
pub(crate) fn check_outputs(args: &cli::EvaluateArgs) -> Result<()> {
    let csv = args.csv.as_deref().filter(|p| *p != Path::new("-"));
    for (flag, out) in [("--csv", csv), ("--plot", args.plot.as_deref())] {
        if let (Some(out), Some(input)) = (out, &args.replay) {
            if same_file(out, input) {
                bail!(
                    "{flag} {} is the --replay recording (it would be overwritten): give another file",
                    out.display()
                );
            }
        }
    }
    if let Some(p) = &args.plot {
        let ext = p.extension().and_then(|e| e.to_str()).unwrap_or_default();
        if !PLOT_EXTENSIONS.iter().any(|x| x.eq_ignore_ascii_case(ext)) {
            let file = match p.extension() {
                Some(e) => format!("a file ending in `.{}`", e.to_string_lossy()),
                None => "a file without an extension".to_owned(),
            };
            bail!(
                "--plot {}: cannot draw to {file}: give a .png (or .jpg, .jpeg, .bmp) file",
                p.display()
            );
        }
        if let Some(c) = csv.filter(|c| same_file(p, c)) {
            bail!(
                "--csv {} and --plot {} are the same file (the plot would overwrite the CSV): give each its own",
                c.display(),
                p.display()
            );
        }
        cli::check_output_file("--plot", p)?;
    }
    if let Some(p) = csv {
        cli::check_output_file("--csv", p)?;
    }
    Ok(())
}

/// Whether `a` and `b` name one file: the same path, the same existing file
/// (a link, another spelling), or the same name in the same directory.
fn same_file(a: &Path, b: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    if a == b {
        return true;
    }
    if let (Ok(x), Ok(y)) = (std::fs::metadata(a), std::fs::metadata(b)) {
        return (x.dev(), x.ino()) == (y.dev(), y.ino());
    }
    let place = |p: &Path| {
        let dir = p.parent().filter(|d| !d.as_os_str().is_empty());
        let dir = std::fs::canonicalize(dir.unwrap_or(Path::new("."))).ok()?;
        Some(dir.join(p.file_name()?))
    };
    matches!((place(a), place(b)), (Some(x), Some(y)) if x == y)
}

/// A write error of the `--csv` output, naming the flag and the file (the
/// I/O error stays in the chain: a closed stdout still ends quietly).
pub(crate) fn csv_error(path: &Path) -> impl Fn(std::io::Error) -> anyhow::Error + '_ {
    move |e| {
        let what = if path == Path::new("-") {
            "- (stdout)".to_owned()
        } else {
            path.display().to_string()
        };
        anyhow::Error::new(e).context(format!("--csv {what}: cannot write"))
    }
}

/// The `--csv` output: stdout for `-`, else the file, created.
pub(crate) fn csv_writer(path: &Path) -> Result<Box<dyn Write>> {
    Ok(if path == Path::new("-") {
        Box::new(BufWriter::new(std::io::stdout().lock()))
    } else {
        let file = std::fs::File::create(path).map_err(|e| {
            anyhow::anyhow!("--csv {}: cannot create this file: {e}", path.display())
        })?;
        Box::new(BufWriter::new(file))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plot_extensions_are_those_the_backend_writes_works() {
        use plotters::prelude::*;
        let dir = std::env::temp_dir().join(format!("ee-plot-formats-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let draw = |ext: &str| {
            let path = dir.join(format!("x.{ext}"));
            let root = BitMapBackend::new(&path, (8, 8)).into_drawing_area();
            let written = root.fill(&WHITE).is_ok() && root.present().is_ok();
            drop(root);
            let _ = std::fs::remove_file(&path);
            written
        };
        for ext in PLOT_EXTENSIONS {
            assert!(draw(ext), "{ext}");
            assert!(draw(&ext.to_ascii_uppercase()), "{ext}");
        }
        // Formats of the image crate this build does not encode.
        for ext in [
            "gif", "tif", "tiff", "webp", "ico", "ppm", "tga", "qoi", "jpeg2", "svg",
        ] {
            assert!(!draw(ext), "{ext} is written: add it to PLOT_EXTENSIONS");
        }
        std::fs::remove_dir(&dir).unwrap();
    }

    #[test]
    fn same_file_sees_other_spellings_works() {
        let dir = std::env::temp_dir().join(format!("ee-same-file-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("sub")).unwrap();
        let a = dir.join("a.png");
        assert!(same_file(&a, &a));
        assert!(same_file(&a, &dir.join("sub/../a.png")));
        assert!(same_file(&a, &dir.join("./a.png")));
        assert!(!same_file(&a, &dir.join("b.png")));
        assert!(!same_file(&a, &dir.join("sub/a.png")));
        std::fs::write(&a, b"x").unwrap();
        std::os::unix::fs::symlink(&a, dir.join("link.png")).unwrap();
        assert!(same_file(&dir.join("link.png"), &a));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
