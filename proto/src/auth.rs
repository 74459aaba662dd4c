//! Bearer-token authentication of the `Learner` service. The learner checks every call (health
//! and reflection aside) with [`Check`]; actors and `awet status` send the token with [`Bearer`].
//! A token comes from a file (`--token-file`) or the `AWET_TOKEN` variable, never from a config
//! (a config is printed and hashed).

use std::path::Path;
use std::sync::Arc;

use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::{Request, Status};

/// The environment variable that holds the token when no file is named.
pub const TOKEN_ENV: &str = "AWET_TOKEN";

/// Tokens shorter than this are refused: a guessable token is no credential.
const MIN_TOKEN: usize = 16;

/// The token from `file` (its first line) or else `AWET_TOKEN`; `None` when neither is set.
/// A token must be at least 16 visible ASCII characters.
pub fn read_token(file: Option<&Path>) -> Result<Option<String>, String> {
    let (token, from) = match file {
        Some(f) => {
            let text = std::fs::read_to_string(f).map_err(|e| format!("token file {}: {e}", f.display()))?;
            (text.lines().next().unwrap_or_default().trim().to_owned(), format!("token file {}", f.display()))
        }
        None => match std::env::var(TOKEN_ENV) {
            Ok(t) => (t.trim().to_owned(), TOKEN_ENV.to_owned()),
            Err(_) => return Ok(None),
        },
    };
    if token.len() < MIN_TOKEN || !token.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(format!("{from}: a token must be at least {MIN_TOKEN} visible ASCII characters (no spaces)"));
    }
    Ok(Some(token))
}

fn header(token: &str) -> Result<MetadataValue<Ascii>, String> {
    format!("Bearer {token}").parse().map_err(|_| "the token is not valid in a header".to_owned())
}

/// Adds `authorization: Bearer TOKEN` to every call (nothing without a token).
#[derive(Debug, Clone, Default)]
pub struct Bearer(Option<MetadataValue<Ascii>>);

impl Bearer {
    pub fn new(token: Option<&str>) -> Result<Bearer, String> {
        Ok(Bearer(token.map(header).transpose()?))
    }
}

impl Interceptor for Bearer {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        if let Some(v) = &self.0 {
            request.metadata_mut().insert("authorization", v.clone());
        }
        Ok(request)
    }
}

/// Refuses (`UNAUTHENTICATED`) a call without `authorization: Bearer TOKEN`; lets every call
/// through when the learner has no token.
#[derive(Debug, Clone, Default)]
pub struct Check(Option<Arc<[u8]>>);

impl Check {
    pub fn new(token: Option<&str>) -> Result<Check, String> {
        Ok(Check(token.map(|t| header(t).map(|h| Arc::from(h.as_bytes()))).transpose()?))
    }
}

/// Equal bytes, in a time that depends only on the lengths.
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

impl Interceptor for Check {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let Some(want) = &self.0 else { return Ok(request) };
        match request.metadata().get("authorization") {
            Some(got) if same(got.as_bytes(), want) => Ok(request),
            Some(_) => Err(Status::unauthenticated("wrong bearer token")),
            None => Err(Status::unauthenticated("this learner requires a bearer token (give the actor --token-file or AWET_TOKEN)")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_right_token_passes_and_others_are_refused() {
        let token = "0123456789abcdef-secret";
        let mut check = Check::new(Some(token)).expect("check");
        let mut send = |t: Option<&str>| {
            let r = Bearer::new(t).expect("bearer").call(Request::new(())).expect("bearer");
            check.call(r).map(|_| ()).map_err(|s| s.code())
        };
        assert_eq!(send(Some(token)), Ok(()));
        assert_eq!(send(Some("0123456789abcdef-secreT")), Err(tonic::Code::Unauthenticated));
        assert_eq!(send(Some("0123456789abcdef-secret-and-more")), Err(tonic::Code::Unauthenticated));
        assert_eq!(send(None), Err(tonic::Code::Unauthenticated));
        // No token at the learner: every call passes.
        let r = Bearer::new(Some(token)).expect("bearer").call(Request::new(())).expect("bearer");
        assert!(Check::default().call(r).is_ok());
    }

    #[test]
    fn short_or_odd_tokens_are_refused() {
        let dir = std::env::temp_dir().join(format!("awet-token-{}", std::process::id()));
        for (text, ok) in [("short\n", false), ("has a space in it, long enough\n", false), ("0123456789abcdef\nsecond line\n", true)] {
            std::fs::write(&dir, text).expect("write");
            assert_eq!(read_token(Some(&dir)).is_ok(), ok, "{text:?}");
        }
        assert_eq!(read_token(Some(&dir)).expect("token").as_deref(), Some("0123456789abcdef"));
        let _ = std::fs::remove_file(&dir);
    }
}
