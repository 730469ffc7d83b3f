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

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdlib>
#include <cstring>
#include <mutex>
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

// Joins the group: rank 0 hosts the TCPStore at host:port unless `host_store` is 0 (torchrun's
// agent hosts it), every rank connects, then the Gloo group is built over `prefix`.
void* mcrl_c10d_init(
    const char* host,
    uint16_t port,
    int rank,
    int world,
    int host_store,
    const char* prefix,
    int64_t timeout_ms,
    int64_t beat_ms,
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
    auto opts = c10d::ProcessGroupGloo::Options::create_default(g->timeout);
    opts->timeout = g->timeout;
    g->backend =
        c10::make_intrusive<c10d::ProcessGroupGloo>(g->store, rank, world, opts);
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
