//! Error helpers shared by the crates above this one (record, the murmur library).

/// An error and its sources on one line, joined by ": " (what the CLI prints, and what
/// callers that speak in strings get).
pub fn one_line(e: &(dyn std::error::Error + 'static)) -> String {
    let mut parts = vec![e.to_string()];
    let mut cur = e.source();
    while let Some(s) = cur {
        parts.push(s.to_string());
        cur = s.source();
    }
    parts.join(": ").replace('\n', " ")
}
