// Declarations only (see ../rendezvous/store.h for why this folder exists).
#pragma once
namespace gloo {
namespace transport {
class Device;
class UnboundBuffer;
}  // namespace transport
}  // namespace gloo
