//! The C header's declarations are the exported Rust functions: the same
//! names, the same return and parameter types, one for one (the header is
//! written by hand; this is what keeps it true, without cbindgen in CI).
//! The status codes are the Rust constants.

use std::collections::BTreeMap;
use std::path::Path;

use crate::ffi;

/// `name → (return type, parameter types)`, types spelled in C.
type Signatures = BTreeMap<String, (String, Vec<String>)>;

fn root() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

/// A Rust FFI type in C: `*const c_char` → `const char *`, `*mut *mut
/// Processor` → `EE_Processor **`, `u32` → `uint32_t`.
fn c_type(rust: &str) -> String {
    let rust = rust.trim();
    if let Some(rest) = rust.strip_prefix("*const ") {
        let inner = c_type(rest);
        return if inner.ends_with('*') {
            format!("{inner} const *")
        } else {
            format!("const {inner} *")
        };
    }
    if let Some(rest) = rust.strip_prefix("*mut ") {
        let inner = c_type(rest);
        return if inner.ends_with('*') {
            format!("{inner}*")
        } else {
            format!("{inner} *")
        };
    }
    match rust {
        "c_char" => "char".into(),
        "c_int" => "int".into(),
        "u32" => "uint32_t".into(),
        "u64" => "uint64_t".into(),
        "i32" => "int32_t".into(),
        "f64" => "double".into(),
        "usize" => "size_t".into(),
        "" => "void".into(),
        other => format!("EE_{other}"),
    }
}

/// Every `#[unsafe(no_mangle)] … extern "C" fn ee_…` in the library's sources.
fn rust_signatures() -> Signatures {
    let dir = root().join("capi/src/ffi");
    let mut out = Signatures::new();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let text = std::fs::read_to_string(entry.unwrap().path()).unwrap();
        for (at, _) in text.match_indices("#[unsafe(no_mangle)]") {
            let rest = &text[at..];
            let fn_at = rest.find("fn ee_").expect("an exported fn after no_mangle");
            let sig = &rest[fn_at + 3..rest[fn_at..].find('{').unwrap() + fn_at];
            let open = sig.find('(').unwrap();
            let close = sig.rfind(')').unwrap();
            let name = sig[..open].trim().to_owned();
            let params = sig[open + 1..close]
                .split(',')
                .filter(|p| !p.trim().is_empty())
                .map(|p| c_type(p.split_once(':').expect("name: type").1))
                .collect();
            let ret = sig[close + 1..]
                .trim()
                .strip_prefix("->")
                .unwrap_or("")
                .trim();
            assert!(
                out.insert(name.clone(), (c_type(ret), params)).is_none(),
                "{name} twice"
            );
        }
    }
    out
}

/// Normalises a C type: one space before each `*`, none after, single spaces.
fn norm(c: &str) -> String {
    let spaced = c.replace('*', " * ");
    let words: Vec<&str> = spaced.split_whitespace().collect();
    words.join(" ").replace("* *", "**")
}

/// Every `ee_…(…);` declaration of the header.
fn c_signatures() -> Signatures {
    let header = std::fs::read_to_string(root().join("include/encoder_estimator.h")).unwrap();
    // Declarations only: drop comments and preprocessor lines.
    let mut code = String::new();
    let mut rest = header.as_str();
    while let Some(start) = rest.find("/*") {
        code.push_str(&rest[..start]);
        rest = &rest[start + rest[start..].find("*/").unwrap() + 2..];
    }
    code.push_str(rest);
    let code: String = code
        .lines()
        .filter(|l| !l.trim_start().starts_with('#'))
        .collect::<Vec<_>>()
        .join(" ");
    let mut out = Signatures::new();
    for decl in code.split(';') {
        let Some(open) = decl
            .find("ee_")
            .and_then(|at| decl[at..].find('(').map(|o| at + o))
        else {
            continue;
        };
        if decl.contains("typedef") || decl.contains("struct") && !decl.contains('(') {
            continue;
        }
        let head = &decl[..open];
        let name_at = head
            .rfind(|c: char| !(c.is_alphanumeric() || c == '_'))
            .unwrap()
            + 1;
        let name = head[name_at..].to_owned();
        let ret = norm(&head[..name_at]);
        let close = decl.rfind(')').unwrap();
        let params: Vec<String> = decl[open + 1..close]
            .split(',')
            .map(|p| {
                let p = p.trim();
                if p == "void" {
                    return String::new();
                }
                // Drop the parameter's name (the last identifier).
                let cut = p
                    .rfind(|c: char| !(c.is_alphanumeric() || c == '_'))
                    .unwrap();
                norm(&p[..=cut])
            })
            .filter(|p| !p.is_empty())
            .collect();
        let ret = if ret.is_empty() { "void".into() } else { ret };
        assert!(
            out.insert(name.clone(), (ret, params)).is_none(),
            "{name} declared twice"
        );
    }
    out
}

#[test]
fn header_declares_every_exported_function_with_its_rust_signature() {
    let rust: Signatures = rust_signatures()
        .into_iter()
        .map(|(k, (r, p))| (k, (norm(&r), p.iter().map(|t| norm(t)).collect())))
        .collect();
    let c = c_signatures();
    assert!(
        rust.len() >= 30,
        "found only {} exported functions",
        rust.len()
    );
    let names = |s: &Signatures| s.keys().cloned().collect::<Vec<_>>();
    assert_eq!(names(&c), names(&rust), "header (left) vs Rust (right)");
    for (name, sig) in &rust {
        assert_eq!(&c[name], sig, "{name}: header (left) vs Rust (right)");
    }
}

#[test]
fn header_status_codes_are_the_rust_constants() {
    let header = std::fs::read_to_string(root().join("include/encoder_estimator.h")).unwrap();
    let c: BTreeMap<String, i32> = header
        .lines()
        .filter_map(|l| l.trim().strip_prefix("#define EE_"))
        .filter_map(|l| {
            let (k, v) = l.split_once(char::is_whitespace)?;
            let v = v
                .split("/*")
                .next()?
                .trim()
                .trim_matches(|c| c == '(' || c == ')');
            let known = k == "OK" || k == "TIMEOUT" || k == "NO_DATA" || k == "REJECTED";
            (known || k.starts_with("ERR_")).then(|| (k.to_owned(), v.parse().unwrap()))
        })
        .collect();
    let rust: BTreeMap<String, i32> = [
        ("OK", ffi::EE_OK),
        ("TIMEOUT", ffi::EE_TIMEOUT),
        ("NO_DATA", ffi::EE_NO_DATA),
        ("REJECTED", ffi::EE_REJECTED),
        ("ERR_NULL", ffi::EE_ERR_NULL),
        ("ERR_BUFFER", ffi::EE_ERR_BUFFER),
        ("ERR_INVALID_ARGUMENT", ffi::EE_ERR_INVALID_ARGUMENT),
        ("ERR_CONFIG", ffi::EE_ERR_CONFIG),
        ("ERR_IPC", ffi::EE_ERR_IPC),
        ("ERR_ABI", ffi::EE_ERR_ABI),
        ("ERR_NO_SERVER", ffi::EE_ERR_NO_SERVER),
        ("ERR_INTERRUPTED", ffi::EE_ERR_INTERRUPTED),
        ("ERR_REFUSED", ffi::EE_ERR_REFUSED),
        ("ERR_PANIC", ffi::EE_ERR_PANIC),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_owned(), v))
    .collect();
    assert_eq!(c, rust, "header (left) vs capi/src/ffi/mod.rs (right)");
    // Every status has its own name.
    for v in rust.values() {
        // SAFETY: ee_status_name returns a static NUL-terminated string.
        let name = unsafe { std::ffi::CStr::from_ptr(ffi::ee_status_name(*v)) };
        assert_ne!(name.to_str().unwrap(), "EE_UNKNOWN_STATUS", "{v}");
    }
}
