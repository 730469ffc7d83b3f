// Declarations only (see rendezvous/store.h for why this folder exists). ProcessGroupGloo.hpp's
// inline setTimeout names Context::setTimeout; the shim never calls it.
#pragma once
#include <chrono>
namespace gloo {
class Context {
 public:
  void setTimeout(std::chrono::milliseconds timeout);
};
}  // namespace gloo
