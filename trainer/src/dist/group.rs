//! [`ProcessGroup`]: one rank's membership of a c10d group (libtorch's TCPStore rendezvous and
//! ProcessGroupGloo collectives, through `c10d_shim.cpp`), with the collectives the trainer
//! needs. A failed collective is turned into [`TrainError::Distributed`] that names the rank
//! whose heartbeat stopped, when one did.

use std::ffi::{c_char, c_int, c_void, CStr, CString};
use std::time::Duration;

use tch::{Device, Tensor};

use crate::dist::env::RankEnv;
use crate::dist::Backend;
use crate::error::TrainError;

type CTensor = torch_sys::C_tensor;

extern "C" {
    fn mcrl_c10d_free_string(s: *mut c_char);
    #[allow(clippy::too_many_arguments)]
    fn mcrl_c10d_init(
        host: *const c_char,
        port: u16,
        rank: c_int,
        world: c_int,
        host_store: c_int,
        prefix: *const c_char,
        timeout_ms: i64,
        beat_ms: i64,
        nccl: c_int,
        err: *mut *mut c_char,
    ) -> *mut c_void;
    fn mcrl_c10d_has_nccl() -> c_int;
    fn mcrl_c10d_host_staging(group: *mut c_void) -> c_int;
    fn mcrl_c10d_destroy(group: *mut c_void, broken: c_int);
    fn mcrl_c10d_all_reduce_sum(
        group: *mut c_void,
        t: *mut CTensor,
        err: *mut *mut c_char,
    ) -> c_int;
    fn mcrl_c10d_all_gather(
        group: *mut c_void,
        t: *mut CTensor,
        out: *mut *mut CTensor,
        err: *mut *mut c_char,
    ) -> c_int;
    fn mcrl_c10d_broadcast(
        group: *mut c_void,
        t: *mut CTensor,
        root: c_int,
        err: *mut *mut c_char,
    ) -> c_int;
    fn mcrl_c10d_barrier(group: *mut c_void, err: *mut *mut c_char) -> c_int;
    fn mcrl_c10d_reducer_new(
        group: *mut c_void,
        params: *const *mut CTensor,
        scale: *const f64,
        n: i64,
        bucket_bytes: i64,
        err: *mut *mut c_char,
    ) -> *mut c_void;
    fn mcrl_c10d_reducer_prepare(reducer: *mut c_void);
    fn mcrl_c10d_reducer_finish(reducer: *mut c_void, err: *mut *mut c_char) -> c_int;
    fn mcrl_c10d_reducer_destroy(reducer: *mut c_void);
    fn mcrl_c10d_reducer_counts(reducer: *mut c_void, buckets: *mut i64, overlapped: *mut i64);
    fn mcrl_c10d_lost_ranks(
        group: *mut c_void,
        wait_ms: i64,
        lost: *mut c_int,
        err: *mut *mut c_char,
    ) -> c_int;
}

/// How often each rank writes its heartbeat.
const HEARTBEAT: Duration = Duration::from_millis(500);

fn take_error(err: *mut c_char) -> String {
    if err.is_null() {
        return "no message".into();
    }
    // SAFETY: the shim returns a NUL-terminated string it malloc'd, freed right after.
    let s = unsafe { CStr::from_ptr(err) }
        .to_string_lossy()
        .into_owned();
    unsafe { mcrl_c10d_free_string(err) };
    s
}

/// Whether this build has c10d's NCCL backend (a CUDA build given NCCL's headers).
pub fn nccl_built() -> bool {
    // SAFETY: a constant of the shim.
    unsafe { mcrl_c10d_has_nccl() != 0 }
}

/// One rank of a c10d group.
pub struct ProcessGroup {
    raw: *mut c_void,
    rank: usize,
    world: usize,
    endpoint: String,
    broken: bool,
    /// Gloo: CUDA tensors go through host copies. NCCL: they stay on their device.
    host_staging: bool,
}

// SAFETY: the group is used from one thread at a time (`&mut self` for collectives); c10d's
// objects may be moved between threads.
unsafe impl Send for ProcessGroup {}

impl ProcessGroup {
    /// Joins the group that `env` describes over `backend` (blocks until every rank has
    /// connected, or `timeout` passes).
    pub fn join(env: &RankEnv, timeout: Duration, backend: Backend) -> Result<Self, TrainError> {
        let endpoint = format!("{}:{}", env.master_addr, env.master_port);
        let fail = |reason: String| TrainError::Distributed {
            rank: env.rank,
            world: env.world_size,
            reason,
        };
        let host = CString::new(env.master_addr.clone())
            .map_err(|_| fail("MASTER_ADDR holds a NUL byte".into()))?;
        let prefix = CString::new(env.store_prefix())
            .map_err(|_| fail("the store prefix holds a NUL byte".into()))?;
        let mut err: *mut c_char = std::ptr::null_mut();
        // SAFETY: the strings outlive the call; the shim copies them.
        let raw = unsafe {
            mcrl_c10d_init(
                host.as_ptr(),
                env.master_port,
                env.rank as c_int,
                env.world_size as c_int,
                c_int::from(env.hosts_store()),
                prefix.as_ptr(),
                timeout.as_millis().min(i64::MAX as u128) as i64,
                HEARTBEAT.as_millis() as i64,
                c_int::from(backend == Backend::Nccl),
                &mut err,
            )
        };
        if raw.is_null() {
            return Err(fail(format!(
                "could not join the group at {endpoint} within {} s: {}",
                timeout.as_secs(),
                take_error(err)
            )));
        }
        // SAFETY: `raw` is a live group.
        let host_staging = unsafe { mcrl_c10d_host_staging(raw) } != 0;
        Ok(Self {
            raw,
            rank: env.rank,
            world: env.world_size,
            endpoint,
            broken: false,
            host_staging,
        })
    }

    pub fn rank(&self) -> usize {
        self.rank
    }

    pub fn world(&self) -> usize {
        self.world
    }

    /// Turns a failed collective into an error naming the lost ranks, when the heartbeats
    /// tell them.
    fn failed(&mut self, what: &str, err: *mut c_char) -> TrainError {
        self.broken = true;
        let message = take_error(err);
        let mut lost = vec![0 as c_int; self.world];
        let mut err2: *mut c_char = std::ptr::null_mut();
        // SAFETY: `lost` has `world` slots, as the shim writes.
        let rc = unsafe {
            mcrl_c10d_lost_ranks(
                self.raw,
                (3 * HEARTBEAT.as_millis()) as i64,
                lost.as_mut_ptr(),
                &mut err2,
            )
        };
        let who = if rc != 0 {
            let _ = take_error(err2);
            format!(
                "the rendezvous store at {} no longer answers, so the process that hosts it (rank 0, or torchrun's agent) is lost",
                self.endpoint
            )
        } else {
            let gone: Vec<String> = lost
                .iter()
                .enumerate()
                .filter(|(_, &l)| l != 0)
                .map(|(r, _)| r.to_string())
                .collect();
            match gone.len() {
                0 => "every other rank's heartbeat is still alive".to_string(),
                1 => format!("rank {} is lost (its heartbeat stopped)", gone[0]),
                _ => format!(
                    "ranks {} are lost (their heartbeats stopped)",
                    gone.join(", ")
                ),
            }
        };
        TrainError::Distributed {
            rank: self.rank,
            world: self.world,
            reason: format!("{what} failed: {who}; c10d said: {message}"),
        }
    }

    /// In place: `t` becomes the element-wise sum over all ranks (`t` must be contiguous).
    /// Under Gloo a CUDA tensor goes through a host copy.
    pub fn all_reduce_sum(&mut self, t: &mut Tensor) -> Result<(), TrainError> {
        if self.host_staging && t.device() != Device::Cpu {
            let mut host = t.to_device(Device::Cpu);
            self.all_reduce_sum(&mut host)?;
            t.copy_(&host);
            return Ok(());
        }
        let mut err: *mut c_char = std::ptr::null_mut();
        // SAFETY: `t` is a live tensor; the shim reduces into its storage.
        let rc = unsafe { mcrl_c10d_all_reduce_sum(self.raw, t.as_mut_ptr(), &mut err) };
        if rc != 0 {
            return Err(self.failed("all-reduce", err));
        }
        Ok(())
    }

    /// Every rank's `t`, in rank order.
    pub fn all_gather(&mut self, t: &Tensor) -> Result<Vec<Tensor>, TrainError> {
        let device = t.device();
        let staged = if self.host_staging {
            t.to_device(Device::Cpu)
        } else {
            t.shallow_clone()
        };
        let mut input = staged.contiguous();
        let mut out: Vec<*mut CTensor> = vec![std::ptr::null_mut(); self.world];
        let mut err: *mut c_char = std::ptr::null_mut();
        // SAFETY: `out` has `world` slots; each is filled with a new tensor the Vec below owns.
        let rc = unsafe {
            mcrl_c10d_all_gather(self.raw, input.as_mut_ptr(), out.as_mut_ptr(), &mut err)
        };
        if rc != 0 {
            return Err(self.failed("all-gather", err));
        }
        Ok(out
            .into_iter()
            // SAFETY: each pointer is a `new at::Tensor` handed over to tch.
            .map(|p| unsafe { Tensor::from_ptr(p) }.to_device(device))
            .collect())
    }

    /// In place: `t` becomes rank `root`'s.
    pub fn broadcast(&mut self, t: &mut Tensor, root: usize) -> Result<(), TrainError> {
        if self.host_staging && t.device() != Device::Cpu {
            let mut host = t.to_device(Device::Cpu);
            self.broadcast(&mut host, root)?;
            t.copy_(&host);
            return Ok(());
        }
        let mut err: *mut c_char = std::ptr::null_mut();
        // SAFETY: as in all_reduce_sum.
        let rc = unsafe { mcrl_c10d_broadcast(self.raw, t.as_mut_ptr(), root as c_int, &mut err) };
        if rc != 0 {
            return Err(self.failed("broadcast", err));
        }
        Ok(())
    }

    pub fn barrier(&mut self) -> Result<(), TrainError> {
        let mut err: *mut c_char = std::ptr::null_mut();
        // SAFETY: the group is live.
        let rc = unsafe { mcrl_c10d_barrier(self.raw, &mut err) };
        if rc != 0 {
            return Err(self.failed("barrier", err));
        }
        Ok(())
    }
}

/// DDP's overlap of the gradient all-reduce with backward (the reducer in `c10d_shim.cpp`): a
/// hook on every parameter starts a bucket's all-reduce as soon as backward has produced all
/// its gradients. Buckets follow the order in which the first backward produced them.
pub struct GradientReducer {
    raw: *mut c_void,
}

// SAFETY: as for ProcessGroup.
unsafe impl Send for GradientReducer {}

impl GradientReducer {
    /// Hooks `params`; after every backward [`GradientReducer::finish`] leaves in each
    /// parameter's gradient the sum over ranks times `scale[i]`.
    pub fn new(
        group: &mut ProcessGroup,
        params: &[Tensor],
        scale: &[f64],
        bucket_bytes: i64,
    ) -> Result<Self, TrainError> {
        let mut ptrs: Vec<*mut CTensor> =
            params.iter().map(|t| t.as_ptr() as *mut CTensor).collect();
        let mut err: *mut c_char = std::ptr::null_mut();
        // SAFETY: `ptrs` and `scale` hold `params.len()` entries; the shim copies the tensor
        // handles (sharing their storage) and the scales.
        let raw = unsafe {
            mcrl_c10d_reducer_new(
                group.raw,
                ptrs.as_mut_ptr(),
                scale.as_ptr(),
                params.len().min(scale.len()) as i64,
                bucket_bytes,
                &mut err,
            )
        };
        if raw.is_null() {
            return Err(TrainError::Distributed {
                rank: group.rank,
                world: group.world,
                reason: format!("cannot hook the gradients: {}", take_error(err)),
            });
        }
        Ok(Self { raw })
    }

    /// Before backward: forget the last step's gradients.
    pub fn prepare(&mut self) {
        // SAFETY: `raw` is live.
        unsafe { mcrl_c10d_reducer_prepare(self.raw) };
    }

    /// After backward: waits for every bucket (starting those backward did not) and writes
    /// the reduced gradients back.
    pub fn finish(&mut self, group: &mut ProcessGroup) -> Result<(), TrainError> {
        let mut err: *mut c_char = std::ptr::null_mut();
        // SAFETY: `raw` is live.
        let rc = unsafe { mcrl_c10d_reducer_finish(self.raw, &mut err) };
        if rc != 0 {
            return Err(group.failed("the gradient all-reduce", err));
        }
        Ok(())
    }

    /// The number of buckets, and how many of the last step's all-reduces started while
    /// backward was still running (all of them, once the first step has built the buckets).
    pub fn counts(&self) -> (usize, usize) {
        let (mut buckets, mut overlapped) = (0i64, 0i64);
        // SAFETY: `raw` is live; the shim writes the two counts.
        unsafe { mcrl_c10d_reducer_counts(self.raw, &mut buckets, &mut overlapped) };
        (buckets.max(0) as usize, overlapped.max(0) as usize)
    }

    /// Releases the hooks; after a failed collective the reducer is left to the exit, since
    /// its pending work may still refer to sockets of peers that are gone.
    pub fn release(self, group: &ProcessGroup) {
        if !group.broken {
            // SAFETY: `raw` came from mcrl_c10d_reducer_new and is released once.
            unsafe { mcrl_c10d_reducer_destroy(self.raw) };
        }
    }
}

impl Drop for ProcessGroup {
    fn drop(&mut self) {
        // SAFETY: `raw` came from mcrl_c10d_init and is released once.
        unsafe { mcrl_c10d_destroy(self.raw, c_int::from(self.broken)) };
    }
}
