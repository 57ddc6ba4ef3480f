//! The servers of one namespace as a client sees them: their last `info` (gathered from
//! every server at once), which server holds each of this client's sessions, which
//! servers have left (their liveliness tokens gone), and the choices made from that:
//! where a new session goes (the least loaded) and which server takes the next plan
//! (in turn among those holding the model).

use gats_schemas::{EnvKind, InfoReply, Keys};
use std::collections::{HashMap, HashSet};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;
use tokio::sync::watch;

/// What the client knows of the namespace's servers.
pub(crate) struct Fleet {
    keys: Keys,
    servers: Mutex<Vec<InfoReply>>,
    owners: Mutex<HashMap<u64, String>>,
    placing: Mutex<HashMap<String, u64>>,
    gone: watch::Sender<HashSet<String>>,
    /// The servers whose liveliness tokens are live now.
    alive: Mutex<HashSet<String>>,
    /// A server we have no `info` of announced itself: gather again before choosing.
    stale: AtomicBool,
    next_plan: AtomicUsize,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Fleet {
    pub(crate) fn new(keys: Keys) -> Fleet {
        Fleet {
            keys,
            servers: Mutex::new(Vec::new()),
            owners: Mutex::new(HashMap::new()),
            placing: Mutex::new(HashMap::new()),
            gone: watch::channel(HashSet::new()).0,
            alive: Mutex::new(HashSet::new()),
            stale: AtomicBool::new(false),
            next_plan: AtomicUsize::new(0),
        }
    }

    /// The keys of server `id` ("": an older server without one, the unscoped keys).
    pub(crate) fn keys_of(&self, id: &str) -> Keys {
        if id.is_empty() {
            self.keys.clone()
        } else {
            self.keys.server(id)
        }
    }

    /// The `info`s just gathered, minus the servers known to have left.
    pub(crate) fn set_servers(&self, mut infos: Vec<InfoReply>) {
        let gone = self.gone.borrow().clone();
        infos.retain(|i| !gone.contains(&i.server_id));
        infos.sort_by(|a, b| a.server_id.cmp(&b.server_id));
        *lock(&self.servers) = infos;
        self.stale.store(false, Ordering::Relaxed);
    }

    #[cfg(test)]
    pub(crate) fn servers(&self) -> Vec<InfoReply> {
        lock(&self.servers).clone()
    }

    pub(crate) fn is_stale(&self) -> bool {
        self.stale.load(Ordering::Relaxed)
    }

    /// A liveliness token appeared (`alive`) or went away.
    pub(crate) fn token(&self, id: &str, alive: bool) {
        if alive {
            lock(&self.alive).insert(id.to_string());
            // New, or back (frozen or cut off past its lease, its sessions alive).
            self.gone.send_if_modified(|g| g.remove(id));
            if !lock(&self.servers).iter().any(|s| s.server_id == id) {
                self.stale.store(true, Ordering::Relaxed);
            }
        } else {
            lock(&self.alive).remove(id);
            lock(&self.servers).retain(|s| s.server_id != id);
            self.gone.send_modify(|g| {
                g.insert(id.to_string());
            });
        }
    }

    /// Every server with a live token is among `answered` (and some token is live): a
    /// gathering of `info`s need not wait for more. (Right after a server leaves, a
    /// router may still route a query to it for a while, and that query then only ends
    /// at its timeout.)
    pub(crate) fn all_answered(&self, answered: &HashSet<String>) -> bool {
        let alive = lock(&self.alive);
        !alive.is_empty() && alive.is_subset(answered)
    }

    /// Server `id`'s liveliness token is live now.
    pub(crate) fn is_alive(&self, id: &str) -> bool {
        lock(&self.alive).contains(id)
    }

    pub(crate) fn is_gone(&self, id: &str) -> bool {
        !id.is_empty() && self.gone.borrow().contains(id)
    }

    /// Resolves once server `id` has left (never for "").
    pub(crate) async fn until_gone(&self, id: &str) {
        let mut rx = self.gone.subscribe();
        if id.is_empty() || rx.wait_for(|g| g.contains(id)).await.is_err() {
            std::future::pending::<()>().await;
        }
    }

    /// The server holding session `env_id`: the one this client created it on or was
    /// told of, else the only server, else "" (the unscoped keys).
    pub(crate) fn owner(&self, env_id: u64) -> String {
        if let Some(id) = lock(&self.owners).get(&env_id) {
            return id.clone();
        }
        match lock(&self.servers).as_slice() {
            [only] => only.server_id.clone(),
            _ => String::new(),
        }
    }

    /// Whether server `id` lists the optional request field `feature` in its `info`
    /// (`InfoReply::features`); for "" (the unscoped keys), whether every known server
    /// does. A server this client has no `info` of is taken not to.
    pub(crate) fn accepts(&self, id: &str, feature: &str) -> bool {
        let servers = lock(&self.servers);
        let lists = |s: &InfoReply| s.features.iter().any(|f| f == feature);
        match servers.iter().find(|s| s.server_id == id) {
            Some(s) => lists(s),
            None => id.is_empty() && !servers.is_empty() && servers.iter().all(lists),
        }
    }

    pub(crate) fn set_owner(&self, env_id: u64, server_id: &str) {
        lock(&self.owners).insert(env_id, server_id.to_string());
    }

    pub(crate) fn forget(&self, env_id: u64) {
        lock(&self.owners).remove(&env_id);
    }

    /// Where a new session of `kind` goes: the live server offering it with the least
    /// load (sessions, queued model work and this client's creates in flight), ties to
    /// the smaller id; one that does not offer it if none does (it answers with its
    /// typed error). `None` without servers.
    pub(crate) fn place(&self, kind: EnvKind) -> Option<String> {
        let servers = lock(&self.servers);
        let placing = lock(&self.placing);
        let load = |s: &InfoReply| {
            let busy = s.model_queue * u64::from(kind != EnvKind::Real);
            s.sessions + busy + placing.get(&s.server_id).copied().unwrap_or(0)
        };
        let offering: Vec<&InfoReply> = servers
            .iter()
            .filter(|s| s.env_kinds.contains(&kind))
            .collect();
        let pool: Vec<&InfoReply> = if offering.is_empty() {
            servers.iter().collect()
        } else {
            offering
        };
        pool.into_iter()
            .min_by_key(|s| (load(s), s.sessions))
            .map(|s| s.server_id.clone())
    }

    /// Counts a create in flight on `id` (`delta` ±1).
    pub(crate) fn placing(&self, id: &str, delta: i64) {
        let mut p = lock(&self.placing);
        let n = p.entry(id.to_string()).or_insert(0);
        *n = n.saturating_add_signed(delta);
    }

    /// The model digest most live servers hold (ties: the smaller), if any holds one.
    pub(crate) fn common_digest(&self) -> Option<String> {
        let servers = lock(&self.servers);
        let mut count: HashMap<&str, usize> = HashMap::new();
        for d in servers.iter().filter_map(|s| s.model.as_ref()) {
            *count.entry(&d.digest).or_insert(0) += 1;
        }
        count
            .into_iter()
            .max_by(|a, b| a.1.cmp(&b.1).then(b.0.cmp(a.0)))
            .map(|(d, _)| d.to_string())
    }

    /// The live servers holding model `digest`, from the next one in turn.
    pub(crate) fn planners(&self, digest: &str) -> Vec<String> {
        let ids: Vec<String> = lock(&self.servers)
            .iter()
            .filter(|s| s.model.as_ref().is_some_and(|m| m.digest == digest))
            .map(|s| s.server_id.clone())
            .collect();
        if ids.is_empty() {
            return ids;
        }
        let start = self.next_plan.fetch_add(1, Ordering::Relaxed) % ids.len();
        ids[start..].iter().chain(&ids[..start]).cloned().collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gats_schemas::ModelInfo;

    fn server(id: &str, sessions: u64, queue: u64, digest: &str) -> InfoReply {
        InfoReply {
            server: "gats-serve".into(),
            server_id: id.into(),
            server_version: String::new(),
            protocol_version: gats_schemas::PROTOCOL_VERSION,
            namespace: "t".into(),
            env_kinds: vec![EnvKind::Real, EnvKind::Dream],
            sessions,
            max_sessions: 64,
            model_queue: queue,
            plans_served: 0,
            max_sessions_per_client: 32,
            idle_timeout_s: 300.0,
            max_payload_bytes: 1 << 20,
            features: vec![],
            model: Some(ModelInfo {
                kind: "nets".into(),
                path: "m".into(),
                digest: digest.into(),
                gats_version: String::new(),
                train_steps: 0,
                model_updates: 0,
                wall_s: 0.0,
                train_depth: 0,
                ngf: 0,
                max_plan_depth: 2,
                precision: "f32".into(),
                leaves: "q_prime".into(),
                fidelity: None,
            }),
        }
    }

    #[test]
    fn sessions_go_to_the_least_loaded_live_server() {
        let f = Fleet::new(Keys::new("t"));
        f.set_servers(vec![server("b", 3, 0, "d"), server("a", 2, 4, "d")]);
        // Real envs do not wait on the model: a has fewer sessions.
        assert_eq!(f.place(EnvKind::Real).as_deref(), Some("a"));
        // Dreams do: a's queued model work counts.
        assert_eq!(f.place(EnvKind::Dream).as_deref(), Some("b"));
        // This client's creates in flight count as load too (b: 3 + 4 > a: 2 + 4).
        for _ in 0..4 {
            f.placing("b", 1);
        }
        assert_eq!(f.place(EnvKind::Dream).as_deref(), Some("a"));
        f.placing("b", -4);
        f.token("b", false);
        assert_eq!(f.place(EnvKind::Dream).as_deref(), Some("a"));
        assert!(f.is_gone("b") && !f.is_gone("a") && !f.is_gone(""));
        // A gathered info of a server that has left is not taken back.
        f.set_servers(vec![server("b", 0, 0, "d"), server("a", 9, 9, "d")]);
        assert_eq!(f.servers().len(), 1);
        f.token("c", true);
        assert!(f.is_stale());
        let answered: HashSet<String> = ["a".to_string()].into();
        assert!(!f.all_answered(&answered), "no token of a seen yet");
        f.token("a", true);
        assert!(!f.all_answered(&answered), "c has not answered");
        f.token("c", false);
        assert!(f.all_answered(&answered));
        // A server back after its token went (frozen past its lease) is reachable again.
        f.token("b", true);
        assert!(!f.is_gone("b"));
        // A kind nobody offers goes somewhere, for that server's typed error.
        assert_eq!(f.place(EnvKind::Paired).as_deref(), Some("a"));
    }

    #[test]
    fn plans_take_turns_among_the_servers_of_one_model() {
        let f = Fleet::new(Keys::new("t"));
        f.set_servers(vec![
            server("a", 0, 0, "d1"),
            server("b", 0, 0, "d1"),
            server("c", 0, 0, "d2"),
        ]);
        assert_eq!(f.common_digest().as_deref(), Some("d1"));
        let firsts: Vec<String> = (0..4).map(|_| f.planners("d1")[0].clone()).collect();
        assert_eq!(firsts, ["a", "b", "a", "b"]);
        assert_eq!(f.planners("d2"), ["c"]);
        assert!(f.planners("d3").is_empty());
    }

    #[test]
    fn a_sessions_owner_is_known_or_the_only_server() {
        let f = Fleet::new(Keys::new("t"));
        f.set_servers(vec![server("a", 0, 0, "d"), server("b", 0, 0, "d")]);
        f.set_owner(7, "b");
        assert_eq!(f.owner(7), "b");
        assert_eq!(f.owner(8), "", "unknown with two servers");
        assert_eq!(f.keys_of("b").step(7), "gats/t/srv/b/env/7/step");
        assert_eq!(f.keys_of("").step(8), "gats/t/env/8/step");
        f.forget(7);
        f.set_servers(vec![server("a", 0, 0, "d")]);
        assert_eq!(f.owner(7), "a");
    }

    #[test]
    fn a_request_feature_goes_only_to_servers_that_list_it() {
        let f = Fleet::new(Keys::new("t"));
        assert!(!f.accepts("", "newest_frame"), "no server known");
        let mut new = server("a", 0, 0, "d");
        new.features = vec!["newest_frame".into()];
        f.set_servers(vec![new.clone(), server("b", 0, 0, "d")]);
        assert!(f.accepts("a", "newest_frame"));
        assert!(!f.accepts("a", "other"));
        assert!(!f.accepts("b", "newest_frame"), "b predates it");
        assert!(!f.accepts("c", "newest_frame"), "no info of c");
        assert!(
            !f.accepts("", "newest_frame"),
            "the unscoped keys reach b too"
        );
        f.set_servers(vec![new]);
        assert!(f.accepts("", "newest_frame"));
    }
}
