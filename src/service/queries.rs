//! The queryable `wim/<station>/passes/**`: stored results on request over Zenoh. Its
//! parameters are checked as HTTP checks them; a bad one gets an error reply naming it.

use std::sync::Arc;

use tokio::sync::watch;

use super::bus;
use super::params::{listing, Listing};
use super::shared::stopped;
use super::shared::Shared;
use crate::io::store::StoreError;
use crate::station::result::PassResult;

/// Answers `wim/<station>/passes/**`: `…/passes/<id>` gives that pass; a wildcard gives
/// the recent passes (parameters `limit`, default 10, and `since`/`until` as ns since
/// the Unix epoch or RFC 3339), each reply on `…/passes/<id>`.
pub(super) async fn run(shared: Arc<Shared>, mut stop: watch::Receiver<bool>) {
    let prefix = shared.keys.passes();
    let queryable = match shared
        .session
        .declare_queryable(format!("{prefix}/**"))
        .await
    {
        Ok(q) => q,
        Err(e) => {
            tracing::error!(error = %e, "cannot declare the passes queryable");
            return;
        }
    };
    loop {
        let query = tokio::select! {
            q = queryable.recv_async() => match q { Ok(q) => q, Err(_) => return },
            _ = stopped(&mut stop) => return,
        };
        let key = query.key_expr().as_str().to_string();
        let rest = key.strip_prefix(&format!("{prefix}/")).unwrap_or("");
        let pairs: Vec<(String, String)> = query
            .parameters()
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        let results: Result<Vec<PassResult>, String> =
            if !rest.is_empty() && !rest.contains('*') && !rest.contains('/') {
                let id = rest.to_string();
                match listing(&pairs, &[], 10) {
                    Err(e) => Err(e),
                    Ok(_) => shared
                        .with_store(move |s| Ok(s.pass::<PassResult>(&id)?.into_iter().collect()))
                        .await
                        .map_err(|e| e.to_string()),
                }
            } else {
                match listing(&pairs, &["since", "until", "limit"], 10) {
                    Err(e) => Err(e),
                    Ok(l) => recent(&shared, l).await.map_err(|e| e.to_string()),
                }
            };
        match results {
            Ok(list) => {
                for r in list {
                    let bytes = serde_json::to_vec(&r).unwrap_or_default();
                    let _ = query
                        .reply(format!("{prefix}/{}", r.pass_id), bytes)
                        .encoding(bus::json_encoding("railwim.PassResult"))
                        .await;
                }
            }
            Err(e) => {
                let _ = query.reply_err(e).await;
            }
        }
    }
}

/// The stored results a listing asks for, newest first.
async fn recent(shared: &Arc<Shared>, l: Listing) -> Result<Vec<PassResult>, StoreError> {
    shared
        .with_store(move |s| {
            let list = s.passes(l.since, l.until, l.limit)?;
            let mut out = Vec::new();
            for p in list {
                if let Some(r) = s.pass(&p.pass_id)? {
                    out.push(r);
                }
            }
            Ok(out)
        })
        .await
}
