// The little of rcl's C ABI the native threads call, found in the process's own librcl and
// librcutils (rclpy loaded them), so that the build needs no ROS headers.
#pragma once

#include <dlfcn.h>

#include <cstddef>
#include <cstdint>

namespace fivebar {

// rcutils_allocator_t, as rcutils/allocator.h lays it out.
struct RcutilsAllocator {
  void* (*allocate)(size_t, void*);
  void (*deallocate)(void*, void*);
  void* (*reallocate)(void*, size_t, void*);
  void* (*zero_allocate)(size_t, size_t, void*);
  void* state;
};

// rcutils_uint8_array_t (rcl_serialized_message_t), as rcutils/types/uint8_array.h lays it out.
// A publish reads buffer and buffer_length only; a take may grow the buffer through allocator.
struct SerializedMessage {
  uint8_t* buffer;
  size_t buffer_length;
  size_t buffer_capacity;
  RcutilsAllocator allocator;
};

constexpr int RCL_RET_OK = 0;
constexpr int RCL_RET_SUBSCRIPTION_TAKE_FAILED = 401;  // nothing to take

using RclPublishFn = int (*)(const void* publisher, const void* serialized, void* allocation);
using RclTakeFn = int (*)(const void* subscription, void* serialized, void* message_info, void* allocation);

inline void* loaded_library(const char* soname) { return dlopen(soname, RTLD_NOW | RTLD_NOLOAD); }

}  // namespace fivebar
