//! Key expressions. Every key lives under `gats/<namespace>/`, so that many servers
//! can share one Zenoh network.

/// The first chunk of every gats key.
pub const ROOT: &str = "gats";

/// Namespace used when none is given.
pub const DEFAULT_NAMESPACE: &str = "default";

/// Where a server listens and a client connects unless told otherwise (the Python
/// client's `DEFAULT_ENDPOINT` is the same, checked by its tests against this file).
pub const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// Checks that a namespace is one plain key chunk: non-empty, no `/`, no wildcards,
/// none of the characters Zenoh reserves.
pub fn validate_namespace(ns: &str) -> Result<(), String> {
    if ns.is_empty() {
        return Err("namespace must not be empty".into());
    }
    if let Some(c) = ns
        .chars()
        .find(|c| matches!(c, '/' | '*' | '$' | '?' | '#' | ' '))
    {
        return Err(format!("namespace {ns:?} must not contain {c:?}"));
    }
    Ok(())
}

/// The keys of one namespace.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    prefix: String,
}

/// What a key under the namespace addresses.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Route {
    /// `gats/<ns>/info`
    Info,
    /// `gats/<ns>/env/create`
    Create,
    /// `gats/<ns>/env/batch`
    Batch,
    /// `gats/<ns>/env/<id>/reset`
    Reset(u64),
    /// `gats/<ns>/env/<id>/step`
    Step(u64),
    /// `gats/<ns>/env/<id>/render`
    Render(u64),
    /// `gats/<ns>/env/<id>/close`
    Close(u64),
    /// `gats/<ns>/env/<id>/resync`
    Resync(u64),
    /// `gats/<ns>/env/<id>/watched`
    Watched(u64),
    /// `gats/<ns>/plan`
    Plan,
}

impl Keys {
    /// Keys for `namespace` (not validated here; see [`validate_namespace`]).
    pub fn new(namespace: &str) -> Self {
        Keys {
            prefix: format!("{ROOT}/{namespace}"),
        }
    }
    /// `gats/<ns>/**`: what a server declares its queryable on.
    pub fn all(&self) -> String {
        format!("{}/**", self.prefix)
    }
    /// `gats/<ns>/info`
    pub fn info(&self) -> String {
        format!("{}/info", self.prefix)
    }
    /// `gats/<ns>/env/create`
    pub fn create(&self) -> String {
        format!("{}/env/create", self.prefix)
    }
    /// `gats/<ns>/env/batch`
    pub fn batch(&self) -> String {
        format!("{}/env/batch", self.prefix)
    }
    /// `gats/<ns>/env/<id>/reset`
    pub fn reset(&self, env_id: u64) -> String {
        format!("{}/env/{env_id}/reset", self.prefix)
    }
    /// `gats/<ns>/env/<id>/step`
    pub fn step(&self, env_id: u64) -> String {
        format!("{}/env/{env_id}/step", self.prefix)
    }
    /// `gats/<ns>/env/<id>/render`
    pub fn render(&self, env_id: u64) -> String {
        format!("{}/env/{env_id}/render", self.prefix)
    }
    /// `gats/<ns>/env/<id>/close`
    pub fn close(&self, env_id: u64) -> String {
        format!("{}/env/{env_id}/close", self.prefix)
    }
    /// `gats/<ns>/env/<id>/resync`
    pub fn resync(&self, env_id: u64) -> String {
        format!("{}/env/{env_id}/resync", self.prefix)
    }
    /// `gats/<ns>/env/<id>/watched`
    pub fn watched(&self, env_id: u64) -> String {
        format!("{}/env/{env_id}/watched", self.prefix)
    }
    /// `gats/<ns>/plan`
    pub fn plan(&self) -> String {
        format!("{}/plan", self.prefix)
    }
    /// `gats/<ns>/env/<id>/events`: where the session's [`crate::EnvEvent`]s are
    /// published (subscribe; it is not a query).
    pub fn events(&self, env_id: u64) -> String {
        format!("{}/env/{env_id}/events", self.prefix)
    }
    /// `gats/<ns>/env/<id>/act`: where a streaming client publishes [`crate::StreamOp`]s.
    pub fn act(&self, env_id: u64) -> String {
        format!("{}/env/{env_id}/act", self.prefix)
    }
    /// `gats/<ns>/env/*/act`: what the server subscribes to.
    pub fn all_acts(&self) -> String {
        format!("{}/env/*/act", self.prefix)
    }
    /// The session of an `act` key of this namespace.
    pub fn act_env(&self, key: &str) -> Option<u64> {
        let rest = key.strip_prefix(&self.prefix)?.strip_prefix("/env/")?;
        rest.strip_suffix("/act")?.parse().ok()
    }
    /// `gats/<ns>/env/*/events`: every session's events.
    pub fn all_events(&self) -> String {
        format!("{}/env/*/events", self.prefix)
    }

    /// Parses a concrete key of this namespace into its route; `None` for keys that
    /// are not part of the protocol.
    pub fn route(&self, key: &str) -> Option<Route> {
        let rest = key.strip_prefix(&self.prefix)?.strip_prefix('/')?;
        let parts: Vec<&str> = rest.split('/').collect();
        match parts.as_slice() {
            ["info"] => Some(Route::Info),
            ["env", "create"] => Some(Route::Create),
            ["env", "batch"] => Some(Route::Batch),
            ["plan"] => Some(Route::Plan),
            ["env", id, op] => {
                let id: u64 = id.parse().ok()?;
                match *op {
                    "reset" => Some(Route::Reset(id)),
                    "step" => Some(Route::Step(id)),
                    "render" => Some(Route::Render(id)),
                    "close" => Some(Route::Close(id)),
                    "resync" => Some(Route::Resync(id)),
                    "watched" => Some(Route::Watched(id)),
                    _ => None,
                }
            }
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_key_routes_back_to_itself() {
        let k = Keys::new("lab");
        assert_eq!(k.route(&k.info()), Some(Route::Info));
        assert_eq!(k.route(&k.create()), Some(Route::Create));
        assert_eq!(k.route(&k.batch()), Some(Route::Batch));
        assert_eq!(k.route(&k.reset(7)), Some(Route::Reset(7)));
        assert_eq!(k.route(&k.step(u64::MAX)), Some(Route::Step(u64::MAX)));
        assert_eq!(k.route(&k.render(3)), Some(Route::Render(3)));
        assert_eq!(k.route(&k.close(0)), Some(Route::Close(0)));
        assert_eq!(k.route(&k.resync(4)), Some(Route::Resync(4)));
        assert_eq!(k.route(&k.watched(5)), Some(Route::Watched(5)));
        assert_eq!(k.route(&k.plan()), Some(Route::Plan));
    }

    #[test]
    fn foreign_and_malformed_keys_do_not_route() {
        let k = Keys::new("lab");
        assert_eq!(k.route("gats/other/info"), None);
        assert_eq!(k.route("gats/lab/env/x/step"), None);
        assert_eq!(k.route("gats/lab/env/1/jump"), None);
        assert_eq!(k.route("gats/labx/info"), None);
        assert_eq!(k.route("gats/lab/env/-1/step"), None);
        // Events are published, never queried.
        assert_eq!(k.route(&k.events(3)), None);
        assert_eq!(k.events(3), "gats/lab/env/3/events");
        assert_eq!(k.act_env(&k.act(12)), Some(12));
        assert_eq!(k.act_env("gats/lab/env/x/act"), None);
        assert_eq!(k.act_env("gats/other/env/1/act"), None);
        assert_eq!(k.act_env(&k.step(1)), None);
    }

    #[test]
    fn namespaces_with_reserved_characters_are_refused() {
        assert!(validate_namespace("lab-1").is_ok());
        for bad in ["", "a/b", "a*", "$x", "a?b", "a#"] {
            assert!(validate_namespace(bad).is_err(), "{bad:?} accepted");
        }
    }
}
