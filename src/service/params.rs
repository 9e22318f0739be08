//! The parameters of the pass and alarm listings (`since`, `until`, `limit`), one parser
//! for HTTP and the Zenoh queryable, so that both refuse the same input with the same
//! words: an unknown or repeated parameter, a time that is neither ns since the Unix
//! epoch nor RFC 3339, a limit outside 1 to 1000, `until` before `since`.

/// A listing's parameters, checked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Listing {
    pub since: Option<u64>,
    pub until: Option<u64>,
    pub limit: usize,
}

/// Parses `pairs` (name, value) into a listing; `known` names the parameters the
/// listing takes, `limit` is the default limit.
pub fn listing(
    pairs: &[(String, String)],
    known: &[&str],
    limit: usize,
) -> Result<Listing, String> {
    for (i, (k, _)) in pairs.iter().enumerate() {
        if !known.contains(&k.as_str()) {
            return Err(format!(
                "unknown parameter `{k}` (known: {})",
                known.join(", ")
            ));
        }
        if pairs[..i].iter().any(|(j, _)| j == k) {
            return Err(format!("parameter `{k}` given twice"));
        }
    }
    let get = |name: &str| {
        pairs
            .iter()
            .find(|(k, _)| k == name)
            .map(|(_, v)| v.as_str())
    };
    let time = |name: &str| {
        get(name)
            .map(|v| parse_time(v).map_err(|e| format!("parameter `{name}` = {v:?}: {e}")))
            .transpose()
    };
    let (since, until) = (time("since")?, time("until")?);
    if let (Some(a), Some(b)) = (since, until) {
        if b < a {
            return Err("`until` is before `since`".into());
        }
    }
    let limit = match get("limit") {
        None => limit,
        Some(v) => match v.parse::<usize>() {
            Ok(n) if (1..=1000).contains(&n) => n,
            _ => {
                return Err(format!(
                    "parameter `limit` = {v:?}: must be an integer from 1 to 1000"
                ))
            }
        },
    };
    Ok(Listing {
        since,
        until,
        limit,
    })
}

/// Parses a time: integer ns since the Unix epoch, or RFC 3339
/// (`2026-12-16T08:30:00Z`, `2026-12-16T09:30:00.250+01:00`; a space may stand for the
/// `T`).
pub fn parse_time(v: &str) -> Result<u64, String> {
    if !v.is_empty() && v.bytes().all(|b| b.is_ascii_digit()) {
        return v
            .parse::<u64>()
            .map_err(|_| "too large for ns since the Unix epoch".into());
    }
    let text = match v.as_bytes().get(10) {
        Some(b' ') => format!("{}T{}", &v[..10], &v[11..]),
        _ => v.to_string(),
    };
    let t = time::OffsetDateTime::parse(&text, &time::format_description::well_known::Rfc3339)
        .map_err(|e| format!("not ns since the Unix epoch nor an RFC 3339 time ({e})"))?;
    u64::try_from(t.unix_timestamp_nanos()).map_err(|_| "before the Unix epoch".to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_parse_as_ns_or_rfc3339() {
        assert_eq!(
            parse_time("1767225600000000000").unwrap(),
            1_767_225_600_000_000_000
        );
        assert_eq!(
            parse_time("2026-01-01T00:00:00Z").unwrap(),
            1_767_225_600_000_000_000
        );
        assert_eq!(
            parse_time("2026-01-01T01:00:00.25+01:00").unwrap(),
            1_767_225_600_250_000_000
        );
        assert_eq!(
            parse_time("2026-01-01 00:00:00z").unwrap(),
            1_767_225_600_000_000_000
        );
        for bad in [
            "yesterday",
            "2026-13-01T00:00:00Z",
            "2026-02-30T00:00:00Z",
            "2026-01-01T00:00:00",
            "1969-12-31T23:59:59Z",
            "99999999999999999999",
            "",
        ] {
            assert!(parse_time(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn a_listing_refuses_what_it_does_not_know_naming_it() {
        let pairs = |v: &[(&str, &str)]| -> Vec<(String, String)> {
            v.iter()
                .map(|(k, x)| (k.to_string(), x.to_string()))
                .collect()
        };
        let known = ["since", "until", "limit"];
        let ok = listing(&pairs(&[("limit", "5"), ("since", "10")]), &known, 100).unwrap();
        assert_eq!((ok.since, ok.until, ok.limit), (Some(10), None, 5));
        for (bad, says) in [
            (vec![("lmit", "5")], "unknown parameter `lmit`"),
            (vec![("limit", "5"), ("limit", "6")], "given twice"),
            (vec![("limit", "0")], "parameter `limit`"),
            (vec![("since", "soon")], "parameter `since`"),
            (vec![("since", "20"), ("until", "10")], "before `since`"),
        ] {
            let e = listing(&pairs(&bad), &known, 100).unwrap_err();
            assert!(e.contains(says), "{bad:?}: {e}");
        }
    }
}
