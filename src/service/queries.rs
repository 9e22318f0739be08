//! The queryable `wim/<station>/passes/**`: stored results on request over Zenoh.

use std::sync::Arc;

use tokio::sync::watch;

use super::bus;
use super::shared::stopped;
use super::shared::Shared;
use crate::io::store::StoreError;
use crate::station::result::PassResult;

/// Answers `wim/<station>/passes/**`: `…/passes/<id>` gives that pass; a wildcard gives
/// the recent passes (parameters `limit`, default 10, and `since`/`until` as ns since
/// the Unix epoch), each reply on `…/passes/<id>`.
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
        let params = query.parameters();
        let num = |k: &str| params.get(k).and_then(|v| v.parse::<u64>().ok());
        let results: Result<Vec<PassResult>, StoreError> =
            if !rest.is_empty() && !rest.contains('*') && !rest.contains('/') {
                let id = rest.to_string();
                shared
                    .with_store(move |s| Ok(s.pass::<PassResult>(&id)?.into_iter().collect()))
                    .await
            } else {
                let (since, until) = (num("since"), num("until"));
                let limit = num("limit").unwrap_or(10).min(1000) as usize;
                shared
                    .with_store(move |s| {
                        let list = s.passes(since, until, limit)?;
                        let mut out = Vec::new();
                        for p in list {
                            if let Some(r) = s.pass(&p.pass_id)? {
                                out.push(r);
                            }
                        }
                        Ok(out)
                    })
                    .await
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
                let _ = query.reply_err(e.to_string()).await;
            }
        }
    }
}
