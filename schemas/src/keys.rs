//! Key expressions. Every key lives under `gats/<namespace>/`, so that many servers
//! can share one Zenoh network. Several servers may serve one namespace: each answers
//! the same routes under its own scope `gats/<ns>/srv/<server id>/` (where its sessions
//! live, [`Keys::server`]), announces itself with a liveliness token on
//! `gats/<ns>/alive/<server id>`, and answers the unscoped `gats/<ns>/info` beside the
//! others (a client gathers every reply: the fleet).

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

/// Checks that a server id is one plain key chunk, as a namespace is.
pub fn validate_server_id(id: &str) -> Result<(), String> {
    validate_namespace(id).map_err(|e| e.replacen("namespace", "server id", 1))
}

/// The keys of one namespace, or of one server in it ([`Keys::server`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    /// `gats/<ns>`.
    base: String,
    /// `gats/<ns>` or `gats/<ns>/srv/<server id>`: where the routes below live.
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
        let base = format!("{ROOT}/{namespace}");
        Keys {
            prefix: base.clone(),
            base,
        }
    }
    /// The same routes scoped to one server: `gats/<ns>/srv/<server id>/…` (not
    /// validated here; see [`validate_server_id`]).
    pub fn server(&self, server_id: &str) -> Keys {
        Keys {
            base: self.base.clone(),
            prefix: format!("{}/srv/{server_id}", self.base),
        }
    }
    /// `gats/<ns>/info`: every server of the namespace answers it.
    pub fn fleet_info(&self) -> String {
        format!("{}/info", self.base)
    }
    /// `gats/<ns>/alive/<server id>`: the server's liveliness token.
    pub fn alive(&self, server_id: &str) -> String {
        format!("{}/alive/{server_id}", self.base)
    }
    /// `gats/<ns>/alive/*`: every server's token.
    pub fn all_alive(&self) -> String {
        format!("{}/alive/*", self.base)
    }
    /// The server id of an `alive` key of this namespace.
    pub fn alive_server<'k>(&self, key: &'k str) -> Option<&'k str> {
        self.token_id(key, "/alive/")
    }
    /// The id a token key `gats/<ns><kind><id>` of this namespace names (one key chunk).
    fn token_id<'k>(&self, key: &'k str, kind: &str) -> Option<&'k str> {
        key.strip_prefix(&self.base)?
            .strip_prefix(kind)
            .filter(|s| !s.is_empty() && !s.contains('/'))
    }
    /// `gats/<ns>/client/<client id>`: a client's liveliness token, held while its
    /// process lives; a server closes the sessions a client's creates named once its token
    /// has been gone for the server's grace (`--client-grace`).
    pub fn client_alive(&self, client_id: &str) -> String {
        format!("{}/client/{client_id}", self.base)
    }
    /// `gats/<ns>/client/*`: every client's token.
    pub fn all_clients_alive(&self) -> String {
        format!("{}/client/*", self.base)
    }
    /// The client id of a `client` key of this namespace.
    pub fn alive_client<'k>(&self, key: &'k str) -> Option<&'k str> {
        self.token_id(key, "/client/")
    }
    /// `gats/<ns>/srv/*/env/<id>/events`: a session's events whichever server holds it.
    pub fn any_server_events(&self, env_id: u64) -> String {
        format!("{}/srv/*/env/{env_id}/events", self.base)
    }
    /// `<prefix>/**`: every key of these routes.
    pub fn all(&self) -> String {
        format!("{}/**", self.prefix)
    }
    /// What a server declares its queryables on: its own scope's `**`, and of the
    /// unscoped routes `info`, `env/**` and `plan` (never `gats/<ns>/**`, which would
    /// take in the other servers' scopes too).
    pub fn queryables(&self) -> Vec<String> {
        let mut keys = vec![
            format!("{}/info", self.base),
            format!("{}/env/**", self.base),
            format!("{}/plan", self.base),
        ];
        if self.prefix != self.base {
            keys.push(self.all());
        }
        keys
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
    fn a_servers_scope_routes_its_own_keys_only() {
        let ns = Keys::new("lab");
        let a = ns.server("a1");
        assert_eq!(a.step(3), "gats/lab/srv/a1/env/3/step");
        assert_eq!(a.route(&a.step(3)), Some(Route::Step(3)));
        assert_eq!(a.route(&a.create()), Some(Route::Create));
        assert_eq!(a.route(&a.info()), Some(Route::Info));
        assert_eq!(a.route(&ns.server("b2").step(3)), None);
        assert_eq!(a.route(&ns.step(3)), None);
        assert_eq!(ns.route(&a.step(3)), None);
        assert_eq!(a.act_env(&a.act(9)), Some(9));
        assert_eq!(a.act_env(&ns.server("b2").act(9)), None);
        assert_eq!(a.events(4), "gats/lab/srv/a1/env/4/events");
        assert_eq!(a.fleet_info(), ns.info());
        assert_eq!(ns.alive_server(&a.alive("a1")), Some("a1"));
        assert_eq!(ns.alive_server("gats/lab/alive/"), None);
        assert_eq!(ns.alive_server("gats/other/alive/a1"), None);
        assert_eq!(a.client_alive("c7"), "gats/lab/client/c7");
        assert_eq!(ns.alive_client(&a.client_alive("c7")), Some("c7"));
        assert_eq!(ns.alive_client("gats/lab/client/"), None);
        assert_eq!(ns.alive_client(&a.alive("c7")), None);
        assert_eq!(ns.all_clients_alive(), "gats/lab/client/*");
        // The unscoped routes and the own scope; another server's scope is not taken in.
        assert_eq!(
            a.queryables(),
            [
                "gats/lab/info",
                "gats/lab/env/**",
                "gats/lab/plan",
                "gats/lab/srv/a1/**"
            ]
        );
        assert_eq!(ns.queryables().len(), 3);
        assert!(validate_server_id("0f3a").is_ok());
        assert!(validate_server_id("a/b").unwrap_err().contains("server id"));
    }

    #[test]
    fn namespaces_with_reserved_characters_are_refused() {
        assert!(validate_namespace("lab-1").is_ok());
        for bad in ["", "a/b", "a*", "$x", "a?b", "a#"] {
            assert!(validate_namespace(bad).is_err(), "{bad:?} accepted");
        }
    }
}
