/* The timed-frame buffer (see frames.h): a pool of FRAMES_MAX frames and their order by play time.
 * order[0..count-1] are the buffered frames' slots, earliest first; order[count..] the free ones,
 * so taking and freeing a slot moves a few bytes, never a frame. */
#include "frames.h"

frames_t frames;

static uint32_t refused_us; /* the play time refused last: a SYNC WRITE's other goals are not counted again */
static uint8_t refused;

/* a is later than b, in serial order (the clock wraps) */
static uint8_t after(uint32_t a, uint32_t b)
{
    return (int32_t)(a - b) > 0;
}

void frames_init(uint32_t committed_us)
{
    frames.count = 0;
    for (uint8_t i = 0; i < FRAMES_MAX; i++)
        frames.order[i] = i;
    frames.committed_us = committed_us;
    frames.late = frames.dropped = 0;
    refused = 0;
}

void frames_clear(void)
{
    frames.count = 0; /* order[] stays a permutation of the slots: all of them are free now */
}

static void refuse(uint32_t play_us)
{
    if (!refused || refused_us != play_us)
        frames.dropped++;
    refused = 1;
    refused_us = play_us;
}

uint8_t frames_add(uint8_t channel, uint32_t play_us, uint16_t goal, uint32_t now_us)
{
    if (channel >= FRAMES_CHANNELS)
        return FRAME_FULL;
    uint8_t late = !after(play_us, frames.committed_us);
    if (!late && after(play_us, now_us + FRAMES_HORIZON_US)) {
        refuse(play_us);
        return FRAME_TOO_FAR;
    }
    uint8_t pos = 0;
    for (; pos < frames.count; pos++) {
        frame_t *f = &frames.slot[frames.order[pos]];
        if (f->play_us == play_us) { /* another goal of a frame already here */
            f->mask |= (uint32_t)1 << channel;
            f->goal[channel] = goal;
            return late ? FRAME_LATE : FRAME_OK;
        }
        if (after(f->play_us, play_us))
            break;
    }
    if (frames.count == FRAMES_MAX) {
        refuse(play_us);
        return FRAME_FULL;
    }
    uint8_t s = frames.order[frames.count];
    for (uint8_t i = frames.count; i > pos; i--)
        frames.order[i] = frames.order[i - 1];
    frames.order[pos] = s;
    frames.count++;
    frame_t *f = &frames.slot[s];
    f->play_us = play_us;
    f->mask = (uint32_t)1 << channel;
    f->goal[channel] = goal;
    if (late)
        frames.late++;
    return late ? FRAME_LATE : FRAME_OK;
}

/* Frees the earliest frame's slot. */
static void pop(void)
{
    uint8_t s = frames.order[0];
    for (uint8_t i = 1; i < frames.count; i++)
        frames.order[i - 1] = frames.order[i];
    frames.order[--frames.count] = s;
}

uint8_t frames_take(uint32_t period_start_us, void (*apply)(uint8_t channel, uint16_t goal))
{
    uint8_t n = 0;
    while (frames.count && !after(frames.slot[frames.order[0]].play_us, period_start_us)) {
        const frame_t *f = &frames.slot[frames.order[0]];
        for (uint8_t ch = 0; ch < FRAMES_CHANNELS; ch++)
            if (f->mask & ((uint32_t)1 << ch))
                apply(ch, f->goal[ch]);
        pop();
        n++;
    }
    frames.committed_us = period_start_us;
    return n;
}

void frames_forget(uint8_t channel)
{
    if (channel >= FRAMES_CHANNELS)
        return;
    uint8_t kept = 0, n = frames.count;
    uint8_t emptied[FRAMES_MAX], n_emptied = 0;
    for (uint8_t i = 0; i < n; i++) {
        uint8_t s = frames.order[i];
        frames.slot[s].mask &= ~((uint32_t)1 << channel);
        if (frames.slot[s].mask)
            frames.order[kept++] = s;
        else
            emptied[n_emptied++] = s;
    }
    for (uint8_t i = 0; i < n_emptied; i++) /* free again, after the kept ones */
        frames.order[kept + i] = emptied[i];
    frames.count = kept;
}
