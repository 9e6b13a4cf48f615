//! The query of a listing (`GET /v1/runs`, `GET /v1/sessions`): a status, labels,
//! a page size and a cursor, each checked with a message naming it.

use utoipa::ToSchema;

use super::ApiError;

/// A label filter, `key:value` (the value may be empty, the colon may not be missing).
#[derive(Debug, ToSchema)]
#[schema(value_type = String, pattern = "^[^:]*:", example = "drone_id:d7")]
#[allow(dead_code)] // only the API document reads it: the query is parsed by `parse`
pub struct LabelFilter(String);

/// A cursor in the API document: what `encode_cursor` writes.
#[derive(Debug, ToSchema)]
#[schema(value_type = String, pattern = "^[0-9]{1,18}$", example = "1042")]
#[allow(dead_code)] // only the API document reads it: the query is parsed by `parse`
pub struct Cursor(String);

/// The most digits of a cursor: every number of 18 digits is a position (an `i64`).
const CURSOR_DIGITS: usize = 18;

/// Items per page unless `limit` says otherwise, and the most a page may hold.
pub const DEFAULT_LIMIT: u32 = 50;
pub const MAX_LIMIT: u32 = 500;

/// A parsed listing query, its status of type `S`.
#[derive(Debug)]
pub struct ListQuery<S> {
    pub status: Option<S>,
    /// `key:value` pairs; every one must match.
    pub labels: Vec<(String, String)>,
    /// Only items older than this position (from a cursor).
    pub before: Option<i64>,
    pub limit: u32,
    /// The parameters of this listing's own (`extra` of [`parse`]), for its caller to read.
    pub extra: Vec<(String, String)>,
}

/// Parses `status`, `label` (repeated), `limit` and `cursor`; `parse_status` reads a
/// status and `statuses` names them for the message when it does not; the parameters
/// named in `extra` are left for the caller, any other is refused.
pub fn parse<S>(
    pairs: &[(String, String)],
    parse_status: impl Fn(&str) -> Option<S>,
    statuses: &str,
    extra: &[&str],
) -> Result<ListQuery<S>, ApiError> {
    let mut query = ListQuery {
        status: None,
        labels: Vec::new(),
        before: None,
        limit: DEFAULT_LIMIT,
        extra: Vec::new(),
    };
    for (key, value) in pairs {
        match key.as_str() {
            "status" => {
                query.status = Some(
                    parse_status(value)
                        .ok_or_else(|| ApiError::BadRequest(format!("status {value:?} is unknown; use {statuses}")))?,
                )
            }
            "label" => {
                let (k, v) = value.split_once(':').ok_or_else(|| {
                    ApiError::BadRequest(format!("label {value:?} must be key:value, e.g. drone_id:d7"))
                })?;
                query.labels.push((k.to_string(), v.to_string()));
            }
            "limit" => {
                query.limit = value
                    .parse()
                    .ok()
                    .filter(|n| (1..=MAX_LIMIT).contains(n))
                    .ok_or_else(|| {
                        ApiError::BadRequest(format!("limit must be from 1 to {MAX_LIMIT}, got {value:?}"))
                    })?;
            }
            "cursor" => query.before = Some(decode_cursor(value)?),
            other if extra.contains(&other) => query.extra.push((key.clone(), value.clone())),
            other => {
                let names: Vec<&str> = ["status", "label", "limit", "cursor"]
                    .into_iter()
                    .chain(extra.iter().copied())
                    .collect();
                return Err(ApiError::BadRequest(format!(
                    "unknown query parameter {other:?}; use {}",
                    names.join(", ")
                )));
            }
        }
    }
    Ok(query)
}

/// A page's cursor: the position its next page starts below. Plain digits, so that the
/// API document can say exactly which cursors there are (any of them is a valid page).
pub fn encode_cursor(seq: i64) -> String {
    seq.to_string()
}

pub fn decode_cursor(cursor: &str) -> Result<i64, ApiError> {
    Some(cursor)
        .filter(|c| (1..=CURSOR_DIGITS).contains(&c.len()) && c.bytes().all(|b| b.is_ascii_digit()))
        .and_then(|c| c.parse().ok())
        .ok_or_else(|| {
            ApiError::BadRequest("cursor is not one this service gave out; pass next_cursor as it came".into())
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pairs(list: &[(&str, &str)]) -> Vec<(String, String)> {
        list.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect()
    }

    fn yes_no(text: &str) -> Option<bool> {
        match text {
            "yes" => Some(true),
            "no" => Some(false),
            _ => None,
        }
    }

    #[test]
    fn cursors_round_trip_and_foreign_ones_are_refused() {
        assert_eq!(decode_cursor(&encode_cursor(42)).unwrap(), 42);
        assert_eq!(decode_cursor("999999999999999999").unwrap(), 999_999_999_999_999_999);
        for foreign in ["bm9wZQ", "!!", "", "-1", "+1", "9999999999999999999", " 1"] {
            assert!(decode_cursor(foreign).is_err(), "{foreign:?}");
        }
    }

    #[test]
    fn filters_parse_repeated_labels() {
        let query = parse(
            &pairs(&[
                ("status", "yes"),
                ("label", "drone_id:d7"),
                ("label", "mission:m:1"),
                ("limit", "10"),
                ("colour", "red"),
            ]),
            yes_no,
            "yes or no",
            &["colour"],
        )
        .unwrap();
        assert_eq!(query.status, Some(true));
        assert_eq!(query.labels[1], ("mission".to_string(), "m:1".to_string()));
        assert_eq!(query.limit, 10);
        assert_eq!(
            query.extra,
            pairs(&[("colour", "red")]),
            "a listing's own parameter is left to it"
        );
    }

    #[test]
    fn parameters_out_of_range_are_refused_by_name() {
        for (bad, word) in [
            (("limit", "501"), "limit"),
            (("limit", "0"), "limit"),
            (("status", "done"), "yes or no"),
            (("label", "nocolon"), "label"),
            (("colour", "red"), "colour"),
        ] {
            let error = parse(&pairs(&[bad]), yes_no, "yes or no", &["shade"])
                .unwrap_err()
                .to_string();
            assert!(error.contains(word), "{error}");
        }
        let error = parse(&pairs(&[("colour", "red")]), yes_no, "yes or no", &["shade"]).unwrap_err();
        assert!(
            error.to_string().contains("use status, label, limit, cursor, shade"),
            "{error}"
        );
    }
}
