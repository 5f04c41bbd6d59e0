//! Bearer-token access: with `--token-file`, every policy call and every metrics scrape must
//! carry `authorization: Bearer <token>`, or is answered `UNAUTHENTICATED` (HTTP 401 for the
//! metrics). The comparison is of SHA-256 digests in constant time (`subtle`), so neither the
//! token's bytes nor its length leak through timing.

use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;
use tonic::service::Interceptor;
use tonic::{Request, Status};

/// The token calls must carry, kept as its digest.
pub struct Token {
    digest: [u8; 32],
}

impl Token {
    /// The token in `path`: its one line, surrounding whitespace trimmed.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("{}: cannot read the token file", path.display()))?;
        let token = text.trim();
        if token.is_empty() {
            bail!("{}: the token file is empty", path.display());
        }
        if !token.bytes().all(|b| b.is_ascii_graphic()) {
            bail!(
                "{}: the token must be one word of printable ASCII (no spaces or line breaks)",
                path.display()
            );
        }
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(path)?.permissions().mode();
            if mode & 0o077 != 0 {
                tracing::warn!(
                    "{}: the token file is readable by other users (mode {:o}); chmod 600 it",
                    path.display(),
                    mode & 0o777
                );
            }
        }
        Ok(Self::new(token))
    }

    pub fn new(token: &str) -> Self {
        Self {
            digest: Sha256::digest(token.as_bytes()).into(),
        }
    }

    /// Whether an `authorization` header value carries this token.
    pub fn admits(&self, authorization: Option<&[u8]>) -> bool {
        let Some(token) = authorization.and_then(|v| v.strip_prefix(b"Bearer ")) else {
            return false;
        };
        let digest: [u8; 32] = Sha256::digest(token).into();
        digest.ct_eq(&self.digest).into()
    }
}

/// The interceptor in front of the policy service: lets a call through when no token is
/// required or when it carries the token.
#[derive(Clone, Default)]
pub struct Gate(pub Option<Arc<Token>>);

impl Gate {
    /// Whether a request with this `authorization` value may proceed.
    pub fn admits(&self, authorization: Option<&[u8]>) -> bool {
        self.0.as_ref().is_none_or(|t| t.admits(authorization))
    }
}

impl Interceptor for Gate {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let header = request
            .metadata()
            .get(disco_rpc::AUTHORIZATION)
            .map(|v| v.as_bytes());
        if self.admits(header) {
            Ok(request)
        } else {
            Err(Status::unauthenticated(
                "this server needs `authorization: Bearer <token>` with its --token-file token",
            ))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_exact_bearer_token_is_admitted() {
        let gate = Gate(Some(Arc::new(Token::new("s3cret"))));
        assert!(gate.admits(Some(b"Bearer s3cret")));
        for wrong in [
            &b"Bearer s3cre"[..],
            b"Bearer s3cret ",
            b"bearer s3cret",
            b"s3cret",
            b"",
        ] {
            assert!(
                !gate.admits(Some(wrong)),
                "{:?}",
                String::from_utf8_lossy(wrong)
            );
        }
        assert!(!gate.admits(None));
        assert!(Gate(None).admits(None));
    }

    #[test]
    fn a_token_file_is_trimmed_and_an_empty_one_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("token");
        std::fs::write(&path, "abc\n").unwrap();
        assert!(Token::read(&path).unwrap().admits(Some(b"Bearer abc")));
        std::fs::write(&path, "  \n").unwrap();
        let err = Token::read(&path).err().unwrap().to_string();
        assert!(err.ends_with("the token file is empty"), "{err}");
    }
}
