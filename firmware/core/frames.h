/* Timed frames: goals the host tags with a play time on the board's clock, buffered here and applied
 * by the motion step that makes the pulses of that time, so the host's and the USB's jitter never
 * reach the servos. A frame is one play time and the goals of the channels written for it (a SYNC
 * WRITE to several IDs, or several packets with the same play time, make one frame).
 *
 * Times are the board clock's µs (hal_clock), 32 bits, compared in serial order: they wrap every
 * 71.6 minutes and any two times in use are less than 35 minutes apart. The rules
 * (docs/firmware.md, "Timed frames"):
 *   - frames are applied in play-time order, whatever order they arrived in;
 *   - late: a frame whose play time is not after the period start the motion step last committed
 *     to is applied by the next motion step (as soon as the board can) and counted in frames_late;
 *   - full: with FRAMES_MAX frames buffered a frame of a new play time is refused (counted in
 *     frames_dropped); the buffered ones stay;
 *   - a play time more than FRAMES_HORIZON_US ahead is refused (counted in frames_dropped too). */
#ifndef FRAMES_H
#define FRAMES_H

#include <stdint.h>

#ifndef FRAMES_MAX
#define FRAMES_MAX 8
#endif
#ifndef FRAMES_CHANNELS
#ifdef BRIDGE_MAX_CHANNELS
#define FRAMES_CHANNELS BRIDGE_MAX_CHANNELS
#else
#define FRAMES_CHANNELS 18
#endif
#endif
#define FRAMES_HORIZON_US 5000000UL /* 5 s: further ahead is a host's clock mistake */

#if FRAMES_CHANNELS > 32
#error "a frame's channel mask has 32 bits"
#endif

enum { FRAME_OK = 0, FRAME_LATE = 1, FRAME_FULL = 2, FRAME_TOO_FAR = 3 };

typedef struct {
    uint32_t play_us;
    uint32_t mask;                    /* bit k: channel k has a goal in this frame */
    uint16_t goal[FRAMES_CHANNELS];   /* ticks, 0..4095 */
} frame_t;

typedef struct {
    frame_t slot[FRAMES_MAX];
    uint8_t order[FRAMES_MAX];        /* slot indices, earliest play time first */
    uint8_t count;
    uint32_t committed_us;            /* the period start the last motion step made pulses for */
    uint16_t late, dropped;           /* since power-on, wrapping */
} frames_t;

extern frames_t frames;

/* Empty, counters 0; `committed_us`: the period start whose pulses are already decided. */
void frames_init(uint32_t committed_us);
/* One channel's goal for `play_us` (`now_us`: the board clock now): FRAME_OK, FRAME_LATE (taken,
 * applied at the next step), FRAME_FULL or FRAME_TOO_FAR (refused). */
uint8_t frames_add(uint8_t channel, uint32_t play_us, uint16_t goal, uint32_t now_us);
/* The motion step for the pulses that start at `period_start_us`: every frame due by then is
 * handed to `apply`, a goal at a time, in play-time order; returns how many frames. */
uint8_t frames_take(uint32_t period_start_us, void (*apply)(uint8_t channel, uint16_t goal));
void frames_forget(uint8_t channel); /* a rebooted channel's buffered goals */
void frames_clear(void);

#endif
