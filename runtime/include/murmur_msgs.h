/*
 * murmur swarm runtime messages, layout version 1 (MSG_VERSION in runtime/src/msg.rs).
 *
 * For bridges that replace the simulated world with real robots (motion capture in, drone
 * commands out). Every struct is the exact C layout of its #[repr(C)] Rust twin; a test
 * (runtime/tests/c_header.rs) compiles this header and checks every size and offset.
 * Little-endian, IEEE-754 floats, CLOCK_MONOTONIC nanosecond stamps.
 *
 * The protocol around these messages (iceoryx2 service names and their exact settings, the
 * type names murmur.FrameHeader.v1 / murmur.Command.v1 / murmur.DistMsg.v1, units, status
 * bits, the hello/goodbye handshake, wake-ups, what the world does when an agent dies,
 * clean-up, versioning) is specified in docs/protocol.md; bridge/ is a world written from it
 * in Python.
 */
#ifndef MURMUR_MSGS_H
#define MURMUR_MSGS_H

#include <stdint.h>

#define MURMUR_MSG_VERSION 1u
#define MURMUR_N_SECTORS 32u
#define MURMUR_N_ACTIONS 130u

/* Status bits of a robot in a frame. */
#define MURMUR_STATUS_STOPPED 1u  /* stopped after touching an obstacle */
#define MURMUR_STATUS_COLLIDED 2u /* collided at least once this episode */
#define MURMUR_STATUS_FAILED 4u   /* its controller is gone */

/* World -> every agent, once per step: this header, then a payload of uint32 words. */
typedef struct murmur_frame_header {
    uint32_t version;     /* MURMUR_MSG_VERSION */
    uint32_t n_robots;
    uint32_t n_flocks;
    uint32_t config_hash; /* fingerprint of the run configuration */
    uint64_t step;
    double sim_time;      /* s */
    uint64_t stamp_ns;    /* CLOCK_MONOTONIC just before sending */
    uint64_t shutdown;    /* non-zero: the run is over */
} murmur_frame_header;

/* Word offsets of the payload arrays, structure of arrays, for N robots and F flocks:
 *   p       float[N][2]   at 0
 *   v       float[N][2]   at 2N
 *   lidar   float[N][32]  at 4N              (sector k centred on azimuth k*pi/16)
 *   targets float[F][4]   at 36N             (p_c.x, p_c.y, v_c.x, v_c.y)
 *   flock   uint16[N]     at 36N + 4F        (packed two per word, zero padded)
 *   status  uint8[N]      at 36N + 4F + ceil(N/2)   (packed four per word)
 *   total words: 36N + 4F + ceil(N/2) + ceil(N/4)
 */
static inline uint32_t murmur_frame_v_offset(uint32_t n) { return 2u * n; }
static inline uint32_t murmur_frame_lidar_offset(uint32_t n) { return 4u * n; }
static inline uint32_t murmur_frame_targets_offset(uint32_t n) { return 36u * n; }
static inline uint32_t murmur_frame_flock_offset(uint32_t n, uint32_t f) { return 36u * n + 4u * f; }
static inline uint32_t murmur_frame_status_offset(uint32_t n, uint32_t f) {
    return murmur_frame_flock_offset(n, f) + (n + 1u) / 2u;
}
static inline uint32_t murmur_frame_words(uint32_t n, uint32_t f) {
    return murmur_frame_status_offset(n, f) + (n + 3u) / 4u;
}

/* Agent i -> its neighbours: its action distribution of one step. */
typedef struct murmur_dist_msg {
    uint32_t version;
    uint32_t robot;
    uint64_t step;
    uint64_t stamp_ns;
    float probs[MURMUR_N_ACTIONS];
} murmur_dist_msg;

/* Agent i -> world: its acceleration for one step, with latency stamps. */
typedef struct murmur_command {
    uint32_t version;
    uint32_t robot;
    uint64_t step;          /* UINT64_MAX: hello, the agent is ready (recv_ns = its incarnation) */
    float accel[2];         /* m/s^2 */
    uint64_t frame_stamp_ns;
    uint64_t recv_ns;
    uint64_t decided_ns;
    uint64_t sent_ns;
} murmur_command;

#endif /* MURMUR_MSGS_H */
