//! A blocking facade over [`crate::Client`], for code without an async runtime.

use crate::{ConnectOptions, Env, Result};
use gats_schemas::*;

/// A blocking client; owns a small runtime that drives the async one.
pub struct Client {
    inner: crate::Client,
    rt: tokio::runtime::Runtime,
}

impl Client {
    /// Connects and checks the protocol version.
    pub fn connect(opts: ConnectOptions) -> Result<Client> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .map_err(|e| crate::ClientError::Zenoh(format!("cannot start a runtime: {e}")))?;
        let inner = rt.block_on(crate::Client::connect(opts))?;
        Ok(Client { inner, rt })
    }

    /// The async client underneath.
    pub fn inner(&self) -> &crate::Client {
        &self.inner
    }

    /// The first server's `info` as of connecting.
    pub fn server_info(&self) -> &InfoReply {
        self.inner.server_info()
    }

    /// The first server's current `info`.
    pub fn info(&self) -> Result<InfoReply> {
        self.rt.block_on(self.inner.info())
    }

    /// Every server of the namespace, as of now.
    pub fn servers(&self) -> Result<Vec<InfoReply>> {
        self.rt.block_on(self.inner.servers())
    }

    /// Opens a session on the least loaded server that offers `kind`.
    pub fn create(&self, kind: EnvKind, options: Option<EnvOptions>) -> Result<CreateReply> {
        self.rt.block_on(self.inner.create(kind, options))
    }

    /// Opens a session on server `server`, or where [`Client::create`] would.
    pub fn create_on(
        &self,
        kind: EnvKind,
        options: Option<EnvOptions>,
        server: Option<&str>,
    ) -> Result<CreateReply> {
        self.rt
            .block_on(self.inner.create_on(kind, options, server))
    }

    /// Resets a session.
    pub fn reset(&self, env_id: u64, seed: Option<u64>) -> Result<ResetReply> {
        self.rt.block_on(self.inner.reset(env_id, seed))
    }

    /// Steps a session.
    pub fn step(&self, env_id: u64, action: i64) -> Result<StepReply> {
        self.rt.block_on(self.inner.step(env_id, action))
    }

    /// Steps or resets many sessions in one query.
    pub fn batch(&self, ops: Vec<BatchOp>) -> Result<BatchReply> {
        self.rt.block_on(self.inner.batch(ops))
    }

    /// Steps or resets many sessions in one query, with the request's other fields
    /// ([`crate::Client::batch_request`]).
    pub fn batch_request(&self, req: BatchRequest) -> Result<BatchReply> {
        self.rt.block_on(self.inner.batch_request(req))
    }

    /// The RGB screen of a session.
    pub fn render(&self, env_id: u64) -> Result<RenderReply> {
        self.rt.block_on(self.inner.render(env_id))
    }

    /// Closes a session.
    pub fn close(&self, env_id: u64) -> Result<CloseReply> {
        self.rt.block_on(self.inner.close(env_id))
    }

    /// Restarts a paired session's dream from the real env's current frames.
    pub fn resync(&self, env_id: u64) -> Result<ResetReply> {
        self.rt.block_on(self.inner.resync(env_id))
    }

    /// The server's planner (see [`crate::plan_request`]).
    pub fn plan(&self, req: &PlanRequest) -> Result<PlanReply> {
        self.rt.block_on(self.inner.plan(req))
    }

    /// Opens a real env session as an [`Env`]; it closes itself when dropped.
    pub fn make_real(&self, options: Option<EnvOptions>) -> Result<RemoteEnv<'_>> {
        self.make(EnvKind::Real, options)
    }

    /// Opens a session of any kind (real, dream, paired) as an [`Env`].
    pub fn make(&self, kind: EnvKind, options: Option<EnvOptions>) -> Result<RemoteEnv<'_>> {
        let created = self.create(kind, options)?;
        Ok(RemoteEnv {
            client: self,
            created,
        })
    }
}

/// One server session seen as an [`Env`].
pub struct RemoteEnv<'c> {
    client: &'c Client,
    created: CreateReply,
}

impl RemoteEnv<'_> {
    /// The session's id.
    pub fn env_id(&self) -> u64 {
        self.created.env_id
    }

    /// What the server said when creating it (spaces, options, action names).
    pub fn spec(&self) -> &CreateReply {
        &self.created
    }

    /// The RGB screen.
    pub fn render(&self) -> Result<Observation> {
        Ok(self.client.render(self.created.env_id)?.frame)
    }
}

impl Env for RemoteEnv<'_> {
    fn reset(&mut self, seed: Option<u64>) -> Result<(Observation, StepInfo)> {
        let r = self.client.reset(self.created.env_id, seed)?;
        Ok((r.obs, r.info))
    }

    fn step(&mut self, action: i64) -> Result<StepReply> {
        self.client.step(self.created.env_id, action)
    }

    fn num_actions(&self) -> u32 {
        self.created.action_space.n
    }

    fn observation_shape(&self) -> &[u32] {
        &self.created.observation_space.shape
    }
}

impl Drop for RemoteEnv<'_> {
    fn drop(&mut self) {
        // Best effort: an expired session is already gone.
        let _ = self.client.close(self.created.env_id);
    }
}
