/* One PWM channel seen as one Dynamixel X-series servo: its control table (laid out at the X
 * series' addresses, plus the channel's pulse calibration in gaps the X series leaves free), the
 * rules for reading and writing it, and the motion that turns Goal Position into pulses.
 * The register list is docs/firmware.md's table and controller/bus/tables.py's PWM-BRIDGE. */
#ifndef SERVO_H
#define SERVO_H

#include <stdint.h>

#define SERVO_MODEL_NUMBER 0x5057u /* "PW": not a ROBOTIS model number */
#define SERVO_FIRMWARE_VERSION 1
#define SERVO_TABLE_SIZE 178
#define SERVO_CENTER 2048 /* position tick at the middle of the range: pulse_center */

/* Register addresses the core itself needs (the rest live only in the table). */
enum {
    REG_ID = 7, REG_BAUD_RATE = 8, REG_TORQUE_ENABLE = 64, REG_GOAL_POSITION = 116,
    REG_TIMED_GOAL = 148, /* play time (4) and goal (4): a timed frame's goal for this channel */
    REG_BOARD_CLOCK = 156,
};

enum { WATCHDOG_RELEASE = 0, WATCHDOG_NEUTRAL = 1 };

/* The EEPROM area: persisted, and writable only while torque is off (as on the X series). */
typedef struct {
    uint8_t id;
    uint8_t return_delay;     /* 2 µs units */
    uint8_t drive_mode;       /* bit 0: reverse */
    uint8_t watchdog_action;  /* WATCHDOG_RELEASE or WATCHDOG_NEUTRAL */
    uint16_t pulse_min;       /* µs: no pulse is ever shorter */
    uint16_t pulse_max;       /* µs: no pulse is ever longer */
    uint16_t pulse_center;    /* µs at position 2048 */
    uint16_t pulse_per_90;    /* µs per 90° (1024 ticks) */
    int32_t homing_offset;    /* ticks: Present Position = horn position + offset */
    uint16_t moving_threshold;
    uint16_t velocity_limit;  /* 0.229 rpm units: the fastest the channel ever moves */
    uint16_t max_position;
    uint16_t min_position;
    uint16_t neutral;         /* ticks: where the watchdog sends the channel */
    uint16_t watchdog_ms;     /* host silence before the watchdog acts; 0 = off */
    uint16_t time_constant_ms; /* of the horn's first-order model behind Present Position */
} servo_settings_t;

typedef struct {
    servo_settings_t s;
    uint8_t channel;
    uint8_t torque;
    uint8_t status_return_level;
    uint8_t watchdog_tripped;
    uint8_t hardware_error;
    uint8_t settings_dirty;   /* settings changed since they were last saved */
    uint16_t profile_velocity;
    int32_t goal;             /* Goal Position as written, ticks */
    int32_t cmd;              /* commanded trajectory (what the pulses say), ticks << 16 */
    int32_t est;              /* the horn's estimated position, ticks << 16 */
    int16_t vel_cmd, vel_est; /* 0.229 rpm units */
    int16_t lo, hi;           /* reachable goals: position limits ∩ pulse limits, ticks */
    uint32_t alpha;           /* first-order step per PWM period, 1/65536 (65536: no lag) */
    uint16_t pulse;           /* pulse being output, 1/16 µs; 0 = none */
} servo_t;

/* Board-wide values that every channel's table shows. */
typedef struct {
    uint8_t baud;             /* Baud Rate register value */
    uint8_t baud_dirty;
    uint32_t frame_us;        /* PWM period */
    uint32_t step_per_unit;   /* ticks << 16 moved per PWM period per velocity unit */
} board_t;

extern board_t board;

void servo_board_init(uint32_t frame_us);
void servo_defaults(servo_settings_t *s, uint8_t channel);
void servo_init(servo_t *sv, uint8_t channel, const servo_settings_t *saved); /* power-on state */
void servo_reboot(servo_t *sv);           /* RAM area back to power-on values */
void servo_settings_changed(servo_t *sv); /* recompute what depends on the EEPROM area */

/* READ: `length` bytes from `address` into out; a DXL result number (0 = ok). */
uint8_t servo_read(const servo_t *sv, uint16_t address, uint16_t length, uint8_t *out);
/* WRITE: check every register touched first (nothing changes on an error), then apply. */
uint8_t servo_write(servo_t *sv, uint16_t address, const uint8_t *data, uint16_t length);

/* Goal Position alone, checked as a WRITE of it is (the control loop's every cycle, a timed frame's
 * at its step): without servo_write's table search and block copy. A DXL result number. */
uint8_t servo_set_goal(servo_t *sv, int32_t ticks);

/* Set by the bridge: whether another channel of the board already has `id`. */
extern uint8_t (*servo_id_taken)(uint8_t id, const servo_t *self);

/* One motion step of `frames` PWM periods, `now_ms` for the watchdog (`heard_ms`: last packet). */
void servo_step(servo_t *sv, uint8_t frames, uint32_t now_ms, uint32_t heard_ms);

/* µs × 16 for a position (ticks << 16, in the Goal Position frame), clamped to the pulse limits. */
uint16_t servo_pulse_for(const servo_t *sv, int32_t pos_q16);

#endif
