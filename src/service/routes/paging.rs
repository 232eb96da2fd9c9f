//! The paging of the list routes (`GET /v1/jobs`, `GET /v1/batches`): a `limit` of 1 to
//! [`MAX_PAGE`] (default [`DEFAULT_PAGE`]) and an opaque cursor, `created_ms:id` of the last item
//! of the previous page (newest first).

use crate::service::error::{ApiError, ApiResult};

/// Most items of one page.
pub const MAX_PAGE: u32 = 200;

/// Items of a page when `limit` is not given.
pub const DEFAULT_PAGE: u32 = 50;

/// The page size asked for, checked.
pub fn page_limit(limit: Option<u32>) -> ApiResult<u32> {
    let limit = limit.unwrap_or(DEFAULT_PAGE);
    if (1..=MAX_PAGE).contains(&limit) {
        Ok(limit)
    } else {
        Err(ApiError::InvalidRequest(format!("limit must be 1 to {MAX_PAGE}")))
    }
}

/// A page from the `limit + 1` items a store returned, and the cursor of the next page (none on
/// the last): `created_ms:id` of the page's last item.
pub fn page<T>(mut items: Vec<T>, limit: u32, key: impl Fn(&T) -> (i64, &str)) -> (Vec<T>, Option<String>) {
    let more = items.len() > limit as usize;
    items.truncate(limit as usize);
    let next = if more {
        items.last().map(|last| {
            let (ms, id) = key(last);
            format!("{ms}:{id}")
        })
    } else {
        None
    };
    (items, next)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limits_and_cursors() {
        assert_eq!(page_limit(None).unwrap(), DEFAULT_PAGE);
        assert_eq!(page_limit(Some(MAX_PAGE)).unwrap(), MAX_PAGE);
        assert!(page_limit(Some(0)).is_err() && page_limit(Some(MAX_PAGE + 1)).is_err());
        let items = vec![(30, "c"), (20, "b"), (10, "a")];
        assert_eq!(
            page(items.clone(), 2, |x| (x.0, x.1)),
            (vec![(30, "c"), (20, "b")], Some("20:b".to_string()))
        );
        assert_eq!(page(items, 3, |x| (x.0, x.1)).1, None);
    }
}
