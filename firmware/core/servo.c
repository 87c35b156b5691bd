/* One PWM channel as one X-series servo (see servo.h): the control table, its access rules as
 * the X series has them, and the motion model. No hardware here: outputs go through the bridge. */
#include "servo.h"

#include <stddef.h>
#include <string.h>

#include "dxl.h"
#include "frames.h"
#include "hal.h"
#include "show.h"

board_t board;

/* What each register shows; the table below says where it lives and who may write it. */
enum {
    F_MODEL, F_FIRMWARE, F_ID, F_BAUD, F_RETURN_DELAY, F_DRIVE_MODE, F_OPERATING_MODE, F_PULSE_MIN,
    F_PULSE_MAX, F_PULSE_CENTER, F_HOMING, F_MOVING_THRESHOLD, F_PULSE_PER_90, F_WATCHDOG_ACTION,
    F_VELOCITY_LIMIT, F_MAX_POSITION, F_MIN_POSITION, F_NEUTRAL, F_WATCHDOG_MS, F_TIME_CONSTANT,
    F_CHANNEL, F_TORQUE, F_STATUS_RETURN, F_HARDWARE_ERROR, F_WATCHDOG_STATUS, F_PRESENT_PULSE,
    F_PROFILE_VELOCITY, F_GOAL, F_TICK, F_MOVING, F_MOVING_STATUS, F_LOAD, F_VELOCITY, F_POSITION,
    F_VELOCITY_TRAJECTORY, F_POSITION_TRAJECTORY, F_VOLTAGE, F_TEMPERATURE, F_PLAY_TIME, F_TIMED_GOAL,
    F_CLOCK, F_PERIOD_START, F_PERIOD_US, F_FRAME_CAPACITY, F_FRAMES_QUEUED, F_FRAMES_LATE, F_FRAMES_DROPPED,
    F_SHOW_STATE, F_SHOW_ROWS
};

enum { RW = 1, EEPROM = 2, SIGNED = 4 };
#define GOAL_ADDRESS 116 /* written on its own path too (write_goal) */

typedef struct {
    uint8_t address, size, flags, field;
    int32_t lo, hi; /* writable range */
} reg_t;

static const reg_t regs[] FLASH = {
    {0, 2, 0, F_MODEL, 0, 0},
    {6, 1, 0, F_FIRMWARE, 0, 0},
    {7, 1, RW | EEPROM, F_ID, 0, 252},
    {8, 1, RW | EEPROM, F_BAUD, 0, 4},
    {9, 1, RW | EEPROM, F_RETURN_DELAY, 0, 254},
    {10, 1, RW | EEPROM, F_DRIVE_MODE, 0, 1},
    {11, 1, RW | EEPROM, F_OPERATING_MODE, 3, 3},
    {14, 2, RW | EEPROM, F_PULSE_MIN, 500, 2500},
    {16, 2, RW | EEPROM, F_PULSE_MAX, 500, 2500},
    {18, 2, RW | EEPROM, F_PULSE_CENTER, 500, 2500},
    {20, 4, RW | EEPROM | SIGNED, F_HOMING, -1044479L, 1044479L},
    {24, 4, RW | EEPROM, F_MOVING_THRESHOLD, 0, 1023},
    {28, 2, RW | EEPROM, F_PULSE_PER_90, 100, 2000},
    {30, 1, RW | EEPROM, F_WATCHDOG_ACTION, 0, 1},
    {44, 4, RW | EEPROM, F_VELOCITY_LIMIT, 1, 1023},
    {48, 4, RW | EEPROM, F_MAX_POSITION, 0, 4095},
    {52, 4, RW | EEPROM, F_MIN_POSITION, 0, 4095},
    {56, 2, RW | EEPROM, F_NEUTRAL, 0, 4095},
    {58, 2, RW | EEPROM, F_WATCHDOG_MS, 0, 60000L},
    {60, 2, RW | EEPROM, F_TIME_CONSTANT, 0, 5000},
    {62, 1, EEPROM, F_CHANNEL, 0, 0},
    {64, 1, RW, F_TORQUE, 0, 1},
    {68, 1, RW, F_STATUS_RETURN, 0, 2},
    {70, 1, 0, F_HARDWARE_ERROR, 0, 0},
    {71, 1, 0, F_WATCHDOG_STATUS, 0, 0},
    {86, 2, 0, F_PRESENT_PULSE, 0, 0},
    {112, 4, RW, F_PROFILE_VELOCITY, 0, 32767},
    {GOAL_ADDRESS, 4, RW | SIGNED, F_GOAL, -2147483647L - 1, 2147483647L},
    {120, 2, 0, F_TICK, 0, 0},
    {122, 1, 0, F_MOVING, 0, 0},
    {123, 1, 0, F_MOVING_STATUS, 0, 0},
    {126, 2, SIGNED, F_LOAD, 0, 0},
    {128, 4, SIGNED, F_VELOCITY, 0, 0},
    {132, 4, SIGNED, F_POSITION, 0, 0},
    {136, 4, SIGNED, F_VELOCITY_TRAJECTORY, 0, 0},
    {140, 4, SIGNED, F_POSITION_TRAJECTORY, 0, 0},
    {144, 2, 0, F_VOLTAGE, 0, 0},
    {146, 1, 0, F_TEMPERATURE, 0, 0},
    /* timed frames (frames.h): the pair at 148 is written together, 8 bytes, on its own path
     * (write_timed); the rest is the board's, the same on every channel */
    {REG_TIMED_GOAL, 4, 0, F_PLAY_TIME, 0, 0},
    {REG_TIMED_GOAL + 4, 4, SIGNED, F_TIMED_GOAL, 0, 0},
    {REG_BOARD_CLOCK, 4, 0, F_CLOCK, 0, 0},
    {160, 4, 0, F_PERIOD_START, 0, 0},
    {164, 2, 0, F_PERIOD_US, 0, 0},
    {166, 1, 0, F_FRAME_CAPACITY, 0, 0},
    {167, 1, RW, F_FRAMES_QUEUED, 0, 0}, /* writing 0 empties the buffer */
    {168, 2, 0, F_FRAMES_LATE, 0, 0},
    {170, 2, 0, F_FRAMES_DROPPED, 0, 0},
    /* the standalone show in flash (show.h): its state and length */
    {172, 1, 0, F_SHOW_STATE, 0, 0},
    {174, 4, 0, F_SHOW_ROWS, 0, 0},
};
#define N_REGS (sizeof regs / sizeof regs[0])

/* The first register that ends past `address` (the table is in address order): an access looks at
 * its own registers only, not at all of them. */
static uint8_t reg_first(uint16_t address)
{
    uint8_t lo = 0, hi = N_REGS; /* binary search: registers do not overlap, so their ends are in order too */
    while (lo < hi) {
        uint8_t mid = (uint8_t)((lo + hi) / 2);
        if ((uint16_t)(flash_byte(&regs[mid].address) + flash_byte(&regs[mid].size)) <= address)
            lo = (uint8_t)(mid + 1);
        else
            hi = mid;
    }
    return lo;
}

static uint8_t reg_starts_before(uint8_t i, uint16_t end)
{
    return i < N_REGS && flash_byte(&regs[i].address) < end;
}

static void reg_load(reg_t *r, uint8_t i)
{
#ifdef __AVR__
    memcpy_P(r, &regs[i], sizeof *r);
#else
    *r = regs[i];
#endif
}

/* a / b rounded to nearest, b > 0, either sign of a (C99 division truncates toward zero). */
static int32_t div_round(int32_t a, int32_t b)
{
    return a >= 0 ? (a + b / 2) / b : -((-a + b / 2) / b);
}

static int32_t div_floor(int32_t a, int32_t b)
{
    return a >= 0 ? a / b : -((-a + b - 1) / b);
}

static int32_t clamp32(int32_t v, int32_t lo, int32_t hi)
{
    return v < lo ? lo : v > hi ? hi : v;
}

/* a / 2^bits rounded to nearest, either sign of a: div_round by a power of two without a division */
static int32_t shr_round(int32_t a, uint8_t bits)
{
    int32_t half = (int32_t)1 << (bits - 1);
    return a >= 0 ? (a + half) >> bits : -((-a + half) >> bits);
}

/* a · b / 65536, rounded toward zero, either sign of a, |a| < 2^31, b <= 65536: in 32-bit halves,
 * since a 64-bit product costs the AVR over a thousand cycles */
static int32_t mul_q16(int32_t a, uint32_t b)
{
    uint32_t m = a >= 0 ? (uint32_t)a : (uint32_t)-a;
    uint32_t r = (m >> 16) * b + (((m & 0xFFFFu) * b) >> 16);
    return a >= 0 ? (int32_t)r : -(int32_t)r;
}

static int32_t q16_to_ticks(int32_t q)
{
    return q >= 0 ? (int32_t)(((uint32_t)q + 0x8000u) >> 16) : -(int32_t)(((uint32_t)(-q) + 0x8000u) >> 16);
}

void servo_board_init(uint32_t frame_us)
{
    board.frame_us = frame_us;
    /* one velocity unit is 0.229 rpm = 0.229 · 4096 / 60 ticks/s; per period, in ticks << 16 */
    board.step_per_unit = (uint32_t)((229ull * 4096u * 65536u * frame_us + 30000000000ull) / 60000000000ull);
}

void servo_defaults(servo_settings_t *s, uint8_t channel)
{
    s->id = (uint8_t)(channel + 1);
    s->return_delay = 0;
    s->drive_mode = 0;
    s->watchdog_action = WATCHDOG_NEUTRAL;
    s->pulse_min = 1000;
    s->pulse_max = 2000;
    s->pulse_center = 1500;
    s->pulse_per_90 = 1000;
    s->homing_offset = 0;
    s->moving_threshold = 10;
    s->velocity_limit = 437; /* ≈ 600 °/s, a fast hobby servo (0.1 s per 60°) */
    s->max_position = 4095;
    s->min_position = 0;
    s->neutral = SERVO_CENTER;
    s->watchdog_ms = 1000;
    s->time_constant_ms = 30;
}

/* Tick (Goal Position frame) whose pulse is `us`, as a fraction num/den with den > 0. */
static void tick_for_pulse(const servo_settings_t *s, uint16_t us, int32_t *num, int32_t *den)
{
    int64_t rel = ((int32_t)us - s->pulse_center) * 1024L;
    if (s->drive_mode & 1)
        rel = -rel;
    *den = s->pulse_per_90;
    *num = (int32_t)(rel + (int64_t)(SERVO_CENTER + s->homing_offset) * s->pulse_per_90);
}

void servo_settings_changed(servo_t *sv)
{
    const servo_settings_t *s = &sv->s;
    int32_t na, nb, den;
    tick_for_pulse(s, s->pulse_min, &na, &den);
    tick_for_pulse(s, s->pulse_max, &nb, &den);
    if (na > nb) {
        int32_t t = na;
        na = nb;
        nb = t;
    }
    int32_t lo = -div_floor(-na, den); /* ceil: every tick inside gives a pulse inside the limits */
    int32_t hi = div_floor(nb, den);
    lo = clamp32(lo, s->min_position, s->max_position);
    hi = clamp32(hi, s->min_position, s->max_position);
    if (lo > hi)
        lo = hi; /* disjoint limits: hold one tick; the pulse clamp still keeps the output inside */
    sv->lo = (int16_t)lo;
    sv->hi = (int16_t)hi;
    /* backward-Euler first-order lag: est += (cmd - est) · T / (τ + T) each period T */
    uint32_t t_us = board.frame_us;
    sv->alpha = (uint32_t)(((uint64_t)t_us << 16) / ((uint32_t)s->time_constant_ms * 1000u + t_us));
}

static void ram_defaults(servo_t *sv)
{
    sv->torque = 0;
    sv->status_return_level = 2;
    sv->watchdog_tripped = 0;
    sv->hardware_error = 0;
    sv->profile_velocity = 0;
    sv->vel_cmd = sv->vel_est = 0;
    sv->pulse = 0;
    sv->cmd = sv->est;
    sv->goal = q16_to_ticks(sv->est);
}

void servo_init(servo_t *sv, uint8_t channel, const servo_settings_t *saved)
{
    memset(sv, 0, sizeof *sv);
    sv->channel = channel;
    if (saved)
        sv->s = *saved;
    else
        servo_defaults(&sv->s, channel);
    servo_settings_changed(sv);
    /* nothing is known of the horn at power-on: assume it rests at neutral */
    sv->est = clamp32(sv->s.neutral, sv->lo, sv->hi) * 65536L;
    ram_defaults(sv);
}

void servo_reboot(servo_t *sv)
{
    ram_defaults(sv);
}

uint16_t servo_pulse_for(const servo_t *sv, int32_t pos_q16)
{
    const servo_settings_t *s = &sv->s;
    int32_t rel_q4 = shr_round(pos_q16, 12) - (SERVO_CENTER + s->homing_offset) * 16;
    rel_q4 = clamp32(rel_q4, -8192L * 16, 8192L * 16);
    if (s->drive_mode & 1)
        rel_q4 = -rel_q4;
    int32_t x16 = (int32_t)s->pulse_center * 16 + shr_round(rel_q4 * (int32_t)s->pulse_per_90, 10);
    return (uint16_t)clamp32(x16, (int32_t)s->pulse_min * 16, (int32_t)s->pulse_max * 16);
}

/* The timed-frame registers, the board's: apart from get(), which every register of a read passes
 * through, so that the state block's reads cost what they did before them. */
__attribute__((noinline)) static int32_t frame_field(uint8_t field)
{
    uint32_t now_us, start_us;
    switch (field) {
    case F_CLOCK:
    case F_PERIOD_START:
        hal_clock(&now_us, &start_us);
        return (int32_t)(field == F_CLOCK ? now_us : start_us);
    case F_PERIOD_US: return (int32_t)board.frame_us;
    case F_FRAME_CAPACITY: return FRAMES_MAX;
    case F_FRAMES_QUEUED: return frames.count;
    case F_FRAMES_LATE: return frames.late;
    case F_FRAMES_DROPPED: return frames.dropped;
    case F_SHOW_STATE: return show_state();
    case F_SHOW_ROWS: return (int32_t)show_rows();
    default: return 0; /* the timed pair is the buffer's */
    }
}

static int32_t get(const servo_t *sv, uint8_t field)
{
    const servo_settings_t *s = &sv->s;
    int32_t target;
    switch (field) {
    case F_MODEL: return SERVO_MODEL_NUMBER;
    case F_FIRMWARE: return SERVO_FIRMWARE_VERSION;
    case F_ID: return s->id;
    case F_BAUD: return board.baud;
    case F_RETURN_DELAY: return s->return_delay;
    case F_DRIVE_MODE: return s->drive_mode;
    case F_OPERATING_MODE: return 3; /* position control, the only mode a hobby servo has */
    case F_PULSE_MIN: return s->pulse_min;
    case F_PULSE_MAX: return s->pulse_max;
    case F_PULSE_CENTER: return s->pulse_center;
    case F_HOMING: return s->homing_offset;
    case F_MOVING_THRESHOLD: return s->moving_threshold;
    case F_PULSE_PER_90: return s->pulse_per_90;
    case F_WATCHDOG_ACTION: return s->watchdog_action;
    case F_VELOCITY_LIMIT: return s->velocity_limit;
    case F_MAX_POSITION: return s->max_position;
    case F_MIN_POSITION: return s->min_position;
    case F_NEUTRAL: return s->neutral;
    case F_WATCHDOG_MS: return s->watchdog_ms;
    case F_TIME_CONSTANT: return s->time_constant_ms;
    case F_CHANNEL: return sv->channel;
    case F_TORQUE: return sv->torque;
    case F_STATUS_RETURN: return sv->status_return_level;
    case F_HARDWARE_ERROR: return sv->hardware_error;
    case F_WATCHDOG_STATUS: return sv->watchdog_tripped;
    case F_PRESENT_PULSE: return (sv->pulse + 8) >> 4;
    case F_PROFILE_VELOCITY: return sv->profile_velocity;
    case F_GOAL: return sv->goal;
    case F_TICK: return (int32_t)(hal_ms() & 0x7FFF);
    case F_MOVING:
        target = clamp32(sv->goal, sv->lo, sv->hi) * 65536L;
        return sv->torque && (sv->cmd != target || (sv->vel_est < 0 ? -sv->vel_est : sv->vel_est) > s->moving_threshold);
    case F_MOVING_STATUS:
        target = clamp32(sv->goal, sv->lo, sv->hi) * 65536L;
        return (sv->est - target <= 0x10000 && target - sv->est <= 0x10000) | ((sv->torque && sv->cmd != target) << 1);
    case F_VELOCITY: return sv->vel_est;
    case F_POSITION: return q16_to_ticks(sv->est);
    case F_VELOCITY_TRAJECTORY: return sv->vel_cmd;
    case F_POSITION_TRAJECTORY: return q16_to_ticks(sv->cmd);
    default: /* load, voltage, temperature: a hobby servo reports none */
        return field >= F_PLAY_TIME ? frame_field(field) : 0;
    }
}

uint8_t servo_read(const servo_t *sv, uint16_t address, uint16_t length, uint8_t *out)
{
    uint16_t end = (uint16_t)(address + length);
    if ((uint32_t)address + length > SERVO_TABLE_SIZE)
        return DXL_ERR_ACCESS;
    memset(out, 0, length);
    for (uint8_t i = reg_first(address); reg_starts_before(i, end); i++) {
        uint8_t at = flash_byte(&regs[i].address), size = flash_byte(&regs[i].size); /* not the whole entry */
        uint32_t v = (uint32_t)get(sv, flash_byte(&regs[i].field));
        for (uint8_t k = 0; k < size; k++, v >>= 8) { /* a constant shift: a variable one loops on the AVR */
            uint16_t a = (uint16_t)(at + k);
            if (a >= address && a < end)
                out[a - address] = (uint8_t)v;
        }
    }
    return DXL_OK;
}

uint8_t (*servo_id_taken)(uint8_t id, const servo_t *self);

/* Store one checked value into the copy `t`. */
static void put(servo_t *t, uint8_t field, int32_t v)
{
    servo_settings_t *s = &t->s;
    switch (field) {
    case F_ID: s->id = (uint8_t)v; break;
    case F_RETURN_DELAY: s->return_delay = (uint8_t)v; break;
    case F_DRIVE_MODE: s->drive_mode = (uint8_t)v; break;
    case F_PULSE_MIN: s->pulse_min = (uint16_t)v; break;
    case F_PULSE_MAX: s->pulse_max = (uint16_t)v; break;
    case F_PULSE_CENTER: s->pulse_center = (uint16_t)v; break;
    case F_HOMING: s->homing_offset = v; break;
    case F_MOVING_THRESHOLD: s->moving_threshold = (uint16_t)v; break;
    case F_PULSE_PER_90: s->pulse_per_90 = (uint16_t)v; break;
    case F_WATCHDOG_ACTION: s->watchdog_action = (uint8_t)v; break;
    case F_VELOCITY_LIMIT: s->velocity_limit = (uint16_t)v; break;
    case F_MAX_POSITION: s->max_position = (uint16_t)v; break;
    case F_MIN_POSITION: s->min_position = (uint16_t)v; break;
    case F_NEUTRAL: s->neutral = (uint16_t)v; break;
    case F_WATCHDOG_MS: s->watchdog_ms = (uint16_t)v; break;
    case F_TIME_CONSTANT: s->time_constant_ms = (uint16_t)v; break;
    case F_STATUS_RETURN: t->status_return_level = (uint8_t)v; break;
    case F_PROFILE_VELOCITY: t->profile_velocity = (uint16_t)v; break;
    case F_GOAL:
        t->goal = v;
        t->watchdog_tripped = 0;
        break;
    case F_TORQUE:
        if (v && !t->torque) { /* no jump: hold where the horn is thought to be */
            t->cmd = clamp32(t->est, t->lo * 65536L, t->hi * 65536L);
            t->goal = q16_to_ticks(t->cmd);
            t->pulse = servo_pulse_for(t, t->cmd);
        }
        if (!v)
            t->pulse = 0;
        t->torque = (uint8_t)v;
        t->watchdog_tripped = 0;
        break;
    default: break; /* operating mode: only 3 passes the range check */
    }
}

static uint32_t le32(const uint8_t *p)
{
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

/* the checks are the generic path's for this register (servo.h) */
uint8_t servo_set_goal(servo_t *sv, int32_t v)
{
    if (v < sv->s.min_position || v > sv->s.max_position)
        return DXL_ERR_DATA_LIMIT;
    put(sv, F_GOAL, v);
    return DXL_OK;
}

/* A timed frame's goal (play time, then goal): into the frame buffer, checked as a goal is now and
 * again when it is applied. A full buffer is a result fail, a play time past the horizon a data
 * range error; a late frame is taken (frames.h). */
static uint8_t write_timed(servo_t *sv, const uint8_t *data)
{
    int32_t v = (int32_t)le32(data + 4);
    if (v < sv->s.min_position || v > sv->s.max_position)
        return DXL_ERR_DATA_LIMIT;
    uint32_t now_us, start_us;
    hal_clock(&now_us, &start_us);
    uint8_t r = frames_add(sv->channel, le32(data), (uint16_t)v, now_us);
    return r == FRAME_FULL ? DXL_ERR_RESULT_FAIL : r == FRAME_TOO_FAR ? DXL_ERR_DATA_RANGE : DXL_OK;
}

uint8_t servo_write(servo_t *sv, uint16_t address, const uint8_t *data, uint16_t length)
{
    if (address == GOAL_ADDRESS && length == 4)
        return servo_set_goal(sv, (int32_t)le32(data));
    if (address == REG_TIMED_GOAL && length == 8)
        return write_timed(sv, data);
    uint16_t end = (uint16_t)(address + length);
    uint8_t eeprom = 0, clear_frames = 0;
    int32_t baud = board.baud;
    if ((uint32_t)address + length > SERVO_TABLE_SIZE)
        return DXL_ERR_ACCESS;
    uint8_t first = reg_first(address);
    if (!reg_starts_before(first, end))
        return DXL_ERR_ACCESS; /* covers no register */
    /* A block is checked whole before anything changes, so it is written into a copy — except one
     * RAM register (a goal, torque), whose check comes before its only change: in place, no copy. */
    servo_t copy, *t = sv;
    if (reg_starts_before((uint8_t)(first + 1), end) || (flash_byte(&regs[first].flags) & EEPROM)) {
        copy = *sv;
        t = &copy;
    }
    for (uint8_t i = first; reg_starts_before(i, end); i++) {
        reg_t r;
        reg_load(&r, i);
        if (r.address < address || r.address + r.size > address + length)
            return DXL_ERR_DATA_LENGTH; /* a register is written whole or not at all */
        if (!(r.flags & RW) || ((r.flags & EEPROM) && sv->torque))
            return DXL_ERR_ACCESS;
        uint32_t raw = 0;
        for (uint8_t k = r.size; k-- > 0;) /* little endian, most significant byte first */
            raw = raw << 8 | data[r.address - address + k];
        int32_t v = (int32_t)raw;
        if ((r.flags & SIGNED) && r.size == 2)
            v = (int16_t)raw;
        else if ((r.flags & SIGNED) && r.size == 1)
            v = (int8_t)raw;
        else if (!(r.flags & SIGNED) && r.size == 4 && (raw >> 31))
            return DXL_ERR_DATA_RANGE;
        if (v < r.lo || v > r.hi)
            return DXL_ERR_DATA_RANGE;
        if (r.field == F_GOAL && (v < t->s.min_position || v > t->s.max_position))
            return DXL_ERR_DATA_LIMIT;
        if (r.field == F_ID && v != sv->s.id && servo_id_taken && servo_id_taken((uint8_t)v, sv))
            return DXL_ERR_DATA_RANGE; /* another channel of this board has it */
        if (r.field == F_TORQUE && v && sv->hardware_error)
            return DXL_ERR_RESULT_FAIL; /* the output stage does not answer: no torque */
        eeprom |= (uint8_t)((r.flags & EEPROM) != 0);
        if (r.field == F_BAUD)
            baud = v; /* board-wide: committed below with the rest */
        else if (r.field == F_FRAMES_QUEUED)
            clear_frames = 1; /* the board's buffer, also committed below (only 0 passes the range) */
        else
            put(t, r.field, v);
    }
    if (t->s.pulse_min > t->s.pulse_max || t->s.min_position > t->s.max_position)
        return DXL_ERR_DATA_RANGE;
    if (eeprom) { /* torque is off (else access error): the trajectory restarts from the horn */
        servo_settings_changed(t);
        t->settings_dirty = 1;
        t->cmd = t->est;
    }
    if (baud != board.baud) {
        board.baud = (uint8_t)baud;
        board.baud_dirty = 1;
    }
    if (clear_frames)
        frames_clear();
    if (t != sv)
        *sv = *t;
    return DXL_OK;
}

/* Velocity over a motion step of `frames` periods, 0.229 rpm units. A division costs the AVR some
 * 700 cycles: a channel at rest, or slewing at its limit `v` (`step` a period), needs none. */
static int32_t velocity(int32_t moved_q16, uint8_t frames, uint16_t v, int32_t step)
{
    if (moved_q16 == 0)
        return 0;
    if (frames == 1 && (moved_q16 == step || moved_q16 == -step))
        return moved_q16 > 0 ? v : -(int32_t)v;
    return div_round(moved_q16, (int32_t)(frames * board.step_per_unit));
}

void servo_step(servo_t *sv, uint8_t frames, uint32_t now_ms, uint32_t heard_ms)
{
    /* signed: a packet heard after `now_ms` (the step's clock read; the host's bytes are taken between
     * channels) is no silence at all, not 2^32 ms of it */
    int32_t quiet_ms = (int32_t)(now_ms - heard_ms);
    if (sv->torque && sv->s.watchdog_ms && !sv->watchdog_tripped && quiet_ms > (int32_t)sv->s.watchdog_ms) {
        sv->watchdog_tripped = 1;
        if (sv->s.watchdog_action == WATCHDOG_RELEASE) {
            sv->torque = 0;
            sv->pulse = 0;
        } else {
            sv->goal = clamp32(sv->s.neutral, sv->s.min_position, sv->s.max_position);
        }
    }
    if (!sv->torque || frames == 0) {
        sv->vel_cmd = sv->vel_est = 0;
        return;
    }
    int32_t target = clamp32(sv->goal, sv->lo, sv->hi) * 65536L;
    uint16_t v = sv->s.velocity_limit;
    if (sv->profile_velocity && sv->profile_velocity < v)
        v = sv->profile_velocity;
    int32_t step = (int32_t)(v * board.step_per_unit);
    int32_t cmd0 = sv->cmd, est0 = sv->est;
    for (uint8_t f = 0; f < frames; f++) {
        int32_t d = target - sv->cmd;
        sv->cmd = d > step ? sv->cmd + step : d < -step ? sv->cmd - step : target;
        sv->est += mul_q16(sv->cmd - sv->est, sv->alpha);
    }
    sv->vel_cmd = (int16_t)velocity(sv->cmd - cmd0, frames, v, step);
    sv->vel_est = (int16_t)velocity(sv->est - est0, frames, v, step);
    sv->pulse = servo_pulse_for(sv, sv->cmd);
}
