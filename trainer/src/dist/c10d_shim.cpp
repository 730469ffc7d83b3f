// The C side of mcrl's data-parallel training: a small C ABI over libtorch's own c10d
// (TCPStore for the rendezvous, ProcessGroupGloo for the collectives), so that mcrl ranks meet
// and communicate exactly as torchrun's and DDP's do. Nothing here moves bytes itself: every
// collective is a c10d::Backend call, waited on with the group's timeout.
//
// Conventions: a function returns 0 on success and non-zero on failure, with *err set to a
// malloc'd message (freed by mcrl_c10d_free_string). Tensors are tch's (`torch::Tensor*`).
//
// Besides the process group, each rank keeps a heartbeat: a thread that writes an increasing
// counter under `heartbeat/<rank>` in the store through a connection of its own, so that when
// a collective fails, the survivors can tell which rank stopped (mcrl_c10d_lost_ranks).

#include <ATen/ATen.h>
#include <torch/csrc/distributed/c10d/PrefixStore.hpp>
#include <torch/csrc/distributed/c10d/ProcessGroupGloo.hpp>
#include <torch/csrc/distributed/c10d/TCPStore.hpp>
#ifdef MCRL_WITH_NCCL
// Only in CUDA builds whose build.rs was given NCCL's and the CUDA toolkit's headers
// (MCRL_NCCL_INCLUDE, scripts/nccl-headers.sh): libtorch_cuda.so holds ProcessGroupNCCL.
#include <torch/csrc/distributed/c10d/ProcessGroupNCCL.hpp>
#endif

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdlib>
#include <cstring>
#include <mutex>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

namespace {

char* copy_string(const std::string& s) {
  char* p = static_cast<char*>(std::malloc(s.size() + 1));
  if (p != nullptr) {
    std::memcpy(p, s.c_str(), s.size() + 1);
  }
  return p;
}

template <class F>
int guarded(char** err, F&& f) {
  try {
    f();
    return 0;
  } catch (const std::exception& e) {
    *err = copy_string(e.what());
  } catch (...) {
    *err = copy_string("an unknown C++ exception");
  }
  return 1;
}

struct Group {
  c10::intrusive_ptr<c10d::Store> store;
  c10::intrusive_ptr<c10d::Backend> backend;
  c10::intrusive_ptr<c10d::Store> beat_store;
  std::thread beat;
  std::mutex mu;
  std::condition_variable cv;
  bool stopping = false;
  int rank = 0;
  int world = 1;
  std::chrono::milliseconds timeout{300000};
  // Gloo reduces host memory: CUDA tensors are copied to the host and back. NCCL takes them
  // where they are.
  bool host_staging = true;
};

std::string beat_key(int rank) {
  return "heartbeat/" + std::to_string(rank);
}

c10::intrusive_ptr<c10d::Store> tcp_store(
    const std::string& host,
    uint16_t port,
    bool is_server,
    std::optional<std::size_t> workers,
    std::chrono::milliseconds timeout,
    const std::string& prefix) {
  c10d::TCPStoreOptions opts;
  opts.port = port;
  opts.isServer = is_server;
  opts.numWorkers = workers;
  opts.waitWorkers = workers.has_value();
  opts.timeout = timeout;
  // torchrun's agent store and a rank-0 store alike may serve other clients.
  opts.multiTenant = true;
  auto tcp = c10::make_intrusive<c10d::TCPStore>(host, opts);
  return c10::make_intrusive<c10d::PrefixStore>(prefix, tcp);
}

}  // namespace

extern "C" {

void mcrl_c10d_free_string(char* s) {
  std::free(s);
}

// Whether this build has the NCCL backend.
int mcrl_c10d_has_nccl() {
#ifdef MCRL_WITH_NCCL
  return 1;
#else
  return 0;
#endif
}

// Joins the group: rank 0 hosts the TCPStore at host:port unless `host_store` is 0 (torchrun's
// agent hosts it), every rank connects, then the Gloo (`nccl` 0) or NCCL (1) group is built
// over `prefix`.
void* mcrl_c10d_init(
    const char* host,
    uint16_t port,
    int rank,
    int world,
    int host_store,
    const char* prefix,
    int64_t timeout_ms,
    int64_t beat_ms,
    int nccl,
    char** err) {
  auto* g = new Group();
  int rc = guarded(err, [&] {
    g->rank = rank;
    g->world = world;
    g->timeout = std::chrono::milliseconds(timeout_ms);
    std::string h(host);
    std::string p(prefix);
    g->store = tcp_store(
        h, port, host_store != 0, static_cast<std::size_t>(world), g->timeout, p);
    g->beat_store = tcp_store(
        h,
        port,
        false,
        std::nullopt,
        std::chrono::milliseconds(std::max<int64_t>(3 * beat_ms, 1000)),
        p);
    // create_default reads GLOO_SOCKET_IFNAME as PyTorch does, else binds to the address this
    // host's name resolves to (loopback when it resolves to none).
    if (nccl != 0) {
#ifdef MCRL_WITH_NCCL
      auto opts = c10d::ProcessGroupNCCL::Options::create();
      opts->timeout = g->timeout;
      g->backend =
          c10::make_intrusive<c10d::ProcessGroupNCCL>(g->store, rank, world, opts);
      g->host_staging = false;
#else
      throw std::runtime_error("this build has no NCCL backend");
#endif
    } else {
      auto opts = c10d::ProcessGroupGloo::Options::create_default(g->timeout);
      opts->timeout = g->timeout;
      g->backend =
          c10::make_intrusive<c10d::ProcessGroupGloo>(g->store, rank, world, opts);
    }
    g->beat = std::thread([g, beat_ms] {
      int64_t n = 0;
      std::unique_lock<std::mutex> lock(g->mu);
      while (!g->stopping) {
        try {
          std::string v = std::to_string(++n);
          g->beat_store->set(beat_key(g->rank), std::vector<uint8_t>(v.begin(), v.end()));
        } catch (...) {
          // The store is gone (its host died): the survivors' next collective says so.
        }
        g->cv.wait_for(lock, std::chrono::milliseconds(beat_ms));
      }
    });
  });
  if (rc != 0) {
    // A half-built group may hold sockets to peers that are gone; leaking it is safer than
    // running destructors that wait on them.
    return nullptr;
  }
  return g;
}

// Ends the heartbeat and releases the group. `broken`: a collective failed, so the backend's
// destructor (which joins its worker threads) is skipped and its memory left to the exit.
void mcrl_c10d_destroy(void* group, int broken) {
  auto* g = static_cast<Group*>(group);
  {
    std::lock_guard<std::mutex> lock(g->mu);
    g->stopping = true;
  }
  g->cv.notify_all();
  if (g->beat.joinable()) {
    g->beat.join();
  }
  if (broken != 0) {
    return;
  }
  delete g;
}

// Whether collectives want host tensors (Gloo) rather than device ones (NCCL).
int mcrl_c10d_host_staging(void* group) {
  return static_cast<Group*>(group)->host_staging ? 1 : 0;
}

// In place: the element-wise sum of `t` over all ranks.
int mcrl_c10d_all_reduce_sum(void* group, at::Tensor* t, char** err) {
  auto* g = static_cast<Group*>(group);
  return guarded(err, [&] {
    std::vector<at::Tensor> tensors{*t};
    c10d::AllreduceOptions opts;
    opts.reduceOp = c10d::ReduceOp::SUM;
    opts.timeout = g->timeout;
    g->backend->allreduce(tensors, opts)->wait(g->timeout);
  });
}

// `out[i]` (world new tensors) = rank i's `t`.
int mcrl_c10d_all_gather(void* group, at::Tensor* t, at::Tensor** out, char** err) {
  auto* g = static_cast<Group*>(group);
  return guarded(err, [&] {
    std::vector<std::vector<at::Tensor>> outputs(1);
    for (int i = 0; i < g->world; ++i) {
      outputs[0].push_back(at::empty_like(*t));
    }
    std::vector<at::Tensor> inputs{*t};
    c10d::AllgatherOptions opts;
    opts.timeout = g->timeout;
    g->backend->allgather(outputs, inputs, opts)->wait(g->timeout);
    for (int i = 0; i < g->world; ++i) {
      out[i] = new at::Tensor(outputs[0][i]);
    }
  });
}

// In place: every rank's `t` becomes rank `root`'s.
int mcrl_c10d_broadcast(void* group, at::Tensor* t, int root, char** err) {
  auto* g = static_cast<Group*>(group);
  return guarded(err, [&] {
    std::vector<at::Tensor> tensors{*t};
    c10d::BroadcastOptions opts;
    opts.rootRank = root;
    opts.timeout = g->timeout;
    g->backend->broadcast(tensors, opts)->wait(g->timeout);
  });
}

int mcrl_c10d_barrier(void* group, char** err) {
  auto* g = static_cast<Group*>(group);
  return guarded(err, [&] {
    c10d::BarrierOptions opts;
    opts.timeout = g->timeout;
    g->backend->barrier(opts)->wait(g->timeout);
  });
}

// After a failed collective: which ranks' heartbeats did not advance over `wait_ms`. Writes
// 1 (lost) or 0 into `lost[0..world)` (this rank: 0). Fails when the store itself cannot be
// reached, which means the rank or agent hosting it is gone.
int mcrl_c10d_lost_ranks(void* group, int64_t wait_ms, int* lost, char** err) {
  auto* g = static_cast<Group*>(group);
  return guarded(err, [&] {
    auto read = [&](int r) -> std::string {
      if (!g->beat_store->check({beat_key(r)})) {
        return std::string();
      }
      auto v = g->beat_store->get(beat_key(r));
      return std::string(v.begin(), v.end());
    };
    std::vector<std::string> before(g->world);
    for (int r = 0; r < g->world; ++r) {
      before[r] = read(r);
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(wait_ms));
    for (int r = 0; r < g->world; ++r) {
      lost[r] = (r != g->rank && read(r) == before[r]) ? 1 : 0;
    }
  });
}

}  // extern "C"

// ---------------------------------------------------------------------------------------------
// The gradient reducer: DDP's overlap of communication with backward, in small. A hook on every
// parameter collects its gradient as backward produces it; when the last gradient of a bucket
// arrives, the bucket is flattened and its all-reduce started, while backward goes on with
// earlier layers. The buckets are laid out in the order the gradients arrived during the first
// backward (DDP's rebuilt buckets), at most `bucket_bytes` each; that first step reduces them
// after backward, in that order. Parameters that got no gradient in the first step are left
// out (and must stay without one). Every rank builds the same graph, so hooks fire, and
// buckets start, in the same order on every rank, as Gloo's matching of collectives needs.

namespace {

struct Reducer {
  Group* group = nullptr;
  std::vector<at::Tensor> params;
  std::vector<double> scale;
  int64_t bucket_bytes = 25 << 20;
  std::vector<unsigned> hook_ids;
  std::mutex mu;
  bool active = true;
  // The first backward's arrival order; empty once the buckets are built.
  bool recording = true;
  std::vector<int> arrival;
  std::vector<at::Tensor> grads;
  std::vector<int> bucket_of;
  std::vector<std::vector<int>> buckets;
  std::vector<int> pending;
  std::vector<c10::intrusive_ptr<c10d::Work>> works;
  std::vector<at::Tensor> flats;
  std::string failure;
  // Buckets of the last step whose all-reduce started while backward was still running.
  int64_t started_in_backward = 0;

  void start_bucket(size_t b) {
    std::vector<at::Tensor> parts;
    for (int i : buckets[b]) {
      auto g = grads[i].to(at::kFloat).reshape({-1});
      parts.push_back(group->host_staging ? g.to(at::kCPU) : g);
    }
    flats[b] = at::cat(parts);
    std::vector<at::Tensor> tensors{flats[b]};
    c10d::AllreduceOptions opts;
    opts.reduceOp = c10d::ReduceOp::SUM;
    opts.timeout = group->timeout;
    works[b] = group->backend->allreduce(tensors, opts);
  }

  void ready(int i, const at::Tensor& grad) {
    std::lock_guard<std::mutex> lock(mu);
    if (!active) {
      return;
    }
    grads[i] = grad.detach();
    if (recording) {
      arrival.push_back(i);
      return;
    }
    int b = bucket_of[i];
    if (b < 0) {
      failure = "a parameter that had no gradient in the first step has one now";
      return;
    }
    if (--pending[b] == 0) {
      try {
        start_bucket(b);
        ++started_in_backward;
      } catch (const std::exception& e) {
        failure = e.what();
      }
    }
  }

  void build_buckets() {
    bucket_of.assign(params.size(), -1);
    buckets.clear();
    int64_t bytes = 0;
    for (int i : arrival) {
      int64_t size = params[i].numel() * 4;
      if (buckets.empty() || (bytes > 0 && bytes + size > bucket_bytes)) {
        buckets.emplace_back();
        bytes = 0;
      }
      buckets.back().push_back(i);
      bucket_of[i] = static_cast<int>(buckets.size()) - 1;
      bytes += size;
    }
    recording = false;
  }

  void prepare() {
    std::lock_guard<std::mutex> lock(mu);
    grads.assign(params.size(), at::Tensor());
    pending.clear();
    for (auto& b : buckets) {
      pending.push_back(static_cast<int>(b.size()));
    }
    works.assign(buckets.size(), c10::intrusive_ptr<c10d::Work>());
    flats.assign(buckets.size(), at::Tensor());
    failure.clear();
    started_in_backward = 0;
  }

  // After backward: the buckets not yet started (all of them in the first step) are started
  // in order, every bucket waited for, and the reduced, scaled gradients written back.
  void finish() {
    std::lock_guard<std::mutex> lock(mu);
    if (!failure.empty()) {
      throw std::runtime_error(failure);
    }
    if (recording) {
      build_buckets();
      works.assign(buckets.size(), c10::intrusive_ptr<c10d::Work>());
      flats.assign(buckets.size(), at::Tensor());
      pending.assign(buckets.size(), 0);
    }
    for (size_t b = 0; b < buckets.size(); ++b) {
      if (!works[b]) {
        for (int i : buckets[b]) {
          if (!grads[i].defined()) {
            throw std::runtime_error(
                "a parameter that had a gradient in the first step has none now");
          }
        }
        start_bucket(b);
      }
    }
    at::NoGradGuard no_grad;
    for (size_t b = 0; b < buckets.size(); ++b) {
      works[b]->wait(group->timeout);
      int64_t offset = 0;
      for (int i : buckets[b]) {
        auto& p = params[i];
        int64_t n = p.numel();
        auto reduced = flats[b].narrow(0, offset, n).view(p.sizes()) * scale[i];
        auto g = p.mutable_grad();
        if (g.defined()) {
          g.copy_(reduced);
        } else {
          p.mutable_grad() = reduced.to(p.device(), p.scalar_type());
        }
        offset += n;
      }
    }
  }
};

}  // namespace

extern "C" {

// A reducer over `n` parameters (tch tensors) of `group`, each gradient multiplied by
// `scale[i]` after the sum over ranks.
void* mcrl_c10d_reducer_new(
    void* group,
    at::Tensor** params,
    const double* scale,
    int64_t n,
    int64_t bucket_bytes,
    char** err) {
  auto* r = new Reducer();
  int rc = guarded(err, [&] {
    r->group = static_cast<Group*>(group);
    r->bucket_bytes = bucket_bytes;
    for (int64_t i = 0; i < n; ++i) {
      r->params.push_back(*params[i]);
      r->scale.push_back(scale[i]);
    }
    r->grads.assign(n, at::Tensor());
    for (int64_t i = 0; i < n; ++i) {
      int idx = static_cast<int>(i);
      r->hook_ids.push_back(
          r->params[i].register_hook([r, idx](const at::Tensor& grad) { r->ready(idx, grad); }));
    }
  });
  if (rc != 0) {
    delete r;
    return nullptr;
  }
  return r;
}

void mcrl_c10d_reducer_prepare(void* reducer) {
  static_cast<Reducer*>(reducer)->prepare();
}

int mcrl_c10d_reducer_finish(void* reducer, char** err) {
  auto* r = static_cast<Reducer*>(reducer);
  return guarded(err, [&] { r->finish(); });
}

// The buckets, and how many of the last step's started during backward.
void mcrl_c10d_reducer_counts(void* reducer, int64_t* buckets, int64_t* overlapped) {
  auto* r = static_cast<Reducer*>(reducer);
  std::lock_guard<std::mutex> lock(r->mu);
  *buckets = static_cast<int64_t>(r->buckets.size());
  *overlapped = r->started_in_backward;
}

void mcrl_c10d_reducer_destroy(void* reducer) {
  auto* r = static_cast<Reducer*>(reducer);
  {
    std::lock_guard<std::mutex> lock(r->mu);
    r->active = false;
  }
  for (size_t i = 0; i < r->params.size(); ++i) {
    r->params[i].remove_hook(r->hook_ids[i]);
  }
  delete r;
}

}  // extern "C"
