//! The one `multipart/form-data` writer (RFC 7578) of commonfate: [`build`] for the worker's
//! `POST /interactions` (named parts with a content type, a boundary checked not to occur in
//! any part, the exact bytes kept so a spooled upload is re-sent byte for byte), and
//! [`write_body`], the unchecked layout under it, for tests and benches that must also send
//! what a well-behaved client would not (a part without a content type, a hostile name).

/// One part of a form.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FormPart {
    /// Field name (`meta`, `before.0`, ...): ASCII without quotes, CR or LF.
    pub name: String,
    /// Content type of the part.
    pub content_type: String,
    /// The bytes.
    pub body: Vec<u8>,
}

/// A built body and the boundary it uses.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Multipart {
    /// The boundary (without the leading dashes).
    pub boundary: String,
    /// The full body.
    pub body: Vec<u8>,
}

impl Multipart {
    /// The `Content-Type` header value.
    pub fn content_type(&self) -> String {
        format!("multipart/form-data; boundary={}", self.boundary)
    }
}

/// Errors building a form.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum MultipartError {
    /// A field name or content type that cannot be written into a header.
    #[error("invalid multipart header value {0:?}")]
    InvalidHeader(String),
}

fn contains(haystack: &[u8], needle: &[u8]) -> bool {
    memchr::memmem::find(haystack, needle).is_some()
}

fn header_safe(s: &str) -> bool {
    !s.is_empty() && s.chars().all(|c| c.is_ascii_graphic() || c == ' ') && !s.contains('"')
}

/// Builds a body from `parts`. `seed` picks the boundary; if it occurs in a part (possible
/// in binary data) another is derived until none does.
pub fn build(parts: &[FormPart], seed: u64) -> Result<Multipart, MultipartError> {
    for p in parts {
        if !header_safe(&p.name) {
            return Err(MultipartError::InvalidHeader(p.name.clone()));
        }
        if !header_safe(&p.content_type) {
            return Err(MultipartError::InvalidHeader(p.content_type.clone()));
        }
    }
    let mut n = seed;
    let boundary = loop {
        let b = format!("commonfate-{n:016x}");
        let dashed = format!("--{b}");
        if !parts.iter().any(|p| contains(&p.body, dashed.as_bytes())) {
            break b;
        }
        // splitmix64 step: a fresh candidate.
        n = n.wrapping_add(0x9E37_79B9_7F4A_7C15);
        n = (n ^ (n >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    };
    let body = write_body(
        parts
            .iter()
            .map(|p| (p.name.as_str(), Some(p.content_type.as_str()), &p.body[..])),
        &boundary,
    );
    Ok(Multipart { boundary, body })
}

/// The body of `parts` — `(name, content type, bytes)`, no `Content-Type` header where it
/// is `None` — with `boundary`, written as given: nothing is checked (see [`build`]).
pub fn write_body<'a>(
    parts: impl IntoIterator<Item = (&'a str, Option<&'a str>, &'a [u8])>,
    boundary: &str,
) -> Vec<u8> {
    let mut body = Vec::new();
    for (name, content_type, bytes) in parts {
        body.extend_from_slice(format!("--{boundary}\r\n").as_bytes());
        body.extend_from_slice(
            format!("Content-Disposition: form-data; name=\"{name}\"\r\n").as_bytes(),
        );
        if let Some(ct) = content_type {
            body.extend_from_slice(format!("Content-Type: {ct}\r\n").as_bytes());
        }
        body.extend_from_slice(b"\r\n");
        body.extend_from_slice(bytes);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    body
}

/// Parses a body built by [`build`] (for tests and fake servers): `(name, content type,
/// bytes)` per part, or `None` if it is malformed.
pub fn parse(body: &[u8], boundary: &str) -> Option<Vec<FormPart>> {
    let delim = format!("--{boundary}");
    let mut out = Vec::new();
    let mut rest = body.strip_prefix(delim.as_bytes())?;
    loop {
        if rest.starts_with(b"--") {
            return Some(out);
        }
        rest = rest.strip_prefix(b"\r\n")?;
        let head_end = memchr::memmem::find(rest, b"\r\n\r\n")?;
        let head = std::str::from_utf8(&rest[..head_end]).ok()?;
        rest = &rest[head_end + 4..];
        let sep = format!("\r\n{delim}");
        let end = memchr::memmem::find(rest, sep.as_bytes())?;
        let mut name = None;
        let mut content_type = String::from("text/plain");
        for line in head.split("\r\n") {
            let (k, v) = line.split_once(':')?;
            match k.trim().to_ascii_lowercase().as_str() {
                "content-disposition" => {
                    let n = v.split("name=\"").nth(1)?.split('"').next()?;
                    name = Some(n.to_string());
                }
                "content-type" => content_type = v.trim().to_string(),
                _ => {}
            }
        }
        out.push(FormPart {
            name: name?,
            content_type,
            body: rest[..end].to_vec(),
        });
        rest = &rest[end + sep.len()..];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn part(name: &str, ct: &str, body: &[u8]) -> FormPart {
        FormPart {
            name: name.into(),
            content_type: ct.into(),
            body: body.to_vec(),
        }
    }

    #[test]
    fn exact_layout() {
        let m = build(&[part("meta", "application/json", b"{}")], 1).unwrap();
        assert_eq!(m.boundary, "commonfate-0000000000000001");
        assert_eq!(
            String::from_utf8(m.body.clone()).unwrap(),
            "--commonfate-0000000000000001\r\n\
             Content-Disposition: form-data; name=\"meta\"\r\n\
             Content-Type: application/json\r\n\r\n{}\r\n\
             --commonfate-0000000000000001--\r\n"
        );
        assert_eq!(
            m.content_type(),
            "multipart/form-data; boundary=commonfate-0000000000000001"
        );
    }

    #[test]
    fn round_trip_with_binary_parts_and_a_colliding_boundary() {
        // The first candidate boundary appears inside the image bytes.
        let evil = b"\x89PNG\r\n--commonfate-0000000000000007\r\n\0\xff".to_vec();
        let parts = vec![
            part("meta", "application/json", br#"{"a":1}"#),
            part("before.0", "image/png", &evil),
            part("after.0", "image/png", b""),
        ];
        let m = build(&parts, 7).unwrap();
        assert_ne!(m.boundary, "commonfate-0000000000000007");
        assert_eq!(parse(&m.body, &m.boundary).unwrap(), parts);
    }

    #[test]
    fn rejects_header_injection() {
        for bad in ["a\"b", "a\r\nX: y", ""] {
            assert!(build(&[part(bad, "image/png", b"x")], 0).is_err());
            assert!(build(&[part("x", bad, b"x")], 0).is_err());
        }
    }

    proptest::proptest! {
        #[test]
        fn any_bytes_round_trip(a in proptest::collection::vec(proptest::num::u8::ANY, 0..300),
                                b in proptest::collection::vec(proptest::num::u8::ANY, 0..300),
                                seed in proptest::num::u64::ANY) {
            let parts = vec![part("lifted.1", "image/png", &a), part("meta", "application/json", &b)];
            let m = build(&parts, seed).unwrap();
            proptest::prop_assert_eq!(parse(&m.body, &m.boundary).unwrap(), parts);
        }
    }
}
