//! A secret (an upstream token, an API key) that never shows in `Debug`,
//! so a config or backend struct can be logged whole without leaking it.

use std::fmt;
use std::str::FromStr;

/// Text to send, never to print: `Debug` and `Display` show `***`.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(String);

impl Secret {
    pub fn new(value: impl Into<String>) -> Self {
        Self(value.into())
    }

    /// The secret itself, for the one place that sends it.
    pub fn expose(&self) -> &str {
        &self.0
    }

    /// None for a value that is empty or only whitespace (an unset variable exported as "").
    pub fn non_empty(value: Option<&Secret>) -> Option<Secret> {
        value.map(|s| s.0.trim()).filter(|v| !v.is_empty()).map(Secret::new)
    }
}

impl fmt::Debug for Secret {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Secret(***)")
    }
}

impl fmt::Display for Secret {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("***")
    }
}

impl FromStr for Secret {
    type Err = std::convert::Infallible;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(Secret::new(s))
    }
}

impl From<&str> for Secret {
    fn from(value: &str) -> Self {
        Secret::new(value)
    }
}

impl From<String> for Secret {
    fn from(value: String) -> Self {
        Secret(value)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn debug_and_display_never_show_the_secret() {
        #[derive(Debug)]
        #[allow(dead_code)]
        struct Config {
            token: Secret,
        }
        let config = Config {
            token: Secret::new("sk-very-secret"),
        };
        let shown = format!("{config:?} {}", config.token);
        assert!(!shown.contains("sk-very-secret"), "{shown}");
        assert_eq!(config.token.expose(), "sk-very-secret");
    }

    #[test]
    fn blank_secrets_count_as_none() {
        assert_eq!(Secret::non_empty(Some(&Secret::new("  "))), None);
        assert_eq!(Secret::non_empty(Some(&Secret::new(" k "))), Some(Secret::new("k")));
        assert_eq!(Secret::non_empty(None), None);
    }
}
