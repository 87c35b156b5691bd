/* The standalone show player (show.h): a state machine the motion step drives once a period. */
#include "show.h"

#include <stddef.h>

#include "bridge.h"
#include "dxl.h"
#include "hal.h"

/* Ten bytes of RAM (the ATmega328P has few): the header's figures are read from flash when needed. */
static struct {
    uint8_t state, columns;
    uint8_t pressed, armed; /* steps the trigger has read active; released since the last show */
    uint8_t cue;            /* the cue output is on */
    uint32_t at_us;         /* board time of row 0's pulses (lead-in, playing) or of the ending's
                             * last step (ending); serial order: the clock wraps */
} show;

#define PERIOD_US le(8, 4)
#define ROWS le(12, 4)
#define SOUND_AT_US le(16, 4)
#define LOOP (hal_show_byte(5) & 1)

static uint32_t le(uint32_t at, uint8_t n)
{
    uint32_t v = 0;
    while (n--)
        v = v << 8 | hal_show_byte(at + n);
    return v;
}

/* a column's servo, by the ID the head profile gives it (NULL if the host has changed it since) */
static servo_t *servo_of(uint8_t column)
{
    return bridge_servo(hal_show_byte(SHOW_HEADER + column));
}

uint8_t show_load(void)
{
    show.state = SHOW_NONE;
    uint32_t size = hal_show_size();
    if (size < SHOW_HEADER + 4 || le(0, 4) != ('A' | 'F' << 8 | (uint32_t)'S' << 16 | (uint32_t)'1' << 24))
        return SHOW_NONE;
    uint8_t columns = hal_show_byte(4);
    uint32_t period = le(8, 4), rows = le(12, 4);
    if (!columns || columns > n_servos || period < 1000 || period > 1000000UL || !rows)
        return SHOW_NONE;
    uint32_t room = size - SHOW_HEADER - 2; /* for the IDs and the rows */
    if (columns >= room || rows > (room - columns) / (2u * columns))
        return SHOW_NONE; /* (which also keeps `end` below from overflowing) */
    uint32_t end = SHOW_HEADER + columns + 2 * rows * columns;
    uint16_t crc = 0;
    for (uint32_t i = 0; i < end; i++)
        crc = dxl_crc_update(crc, hal_show_byte(i));
    if (crc != (uint16_t)le(end, 2))
        return SHOW_NONE;
    for (uint8_t c = 0; c < columns; c++)
        if (servo_of(c) == NULL)
            return SHOW_NONE;
    show.columns = columns;
    show.armed = 0; /* a trigger held at power-on does not start a show: it must be released first */
    show.state = SHOW_READY;
    return SHOW_READY;
}

uint8_t show_state(void)
{
    return show.state;
}

uint32_t show_rows(void)
{
    return show.state == SHOW_NONE ? 0 : ROWS;
}

static void goals_of(uint32_t row)
{
    uint32_t at = SHOW_HEADER + show.columns + 2 * row * show.columns;
    for (uint8_t c = 0; c < show.columns; c++) {
        servo_t *sv = servo_of(c);
        if (sv != NULL)
            servo_set_goal(sv, (int32_t)le(at + 2u * c, 2));
    }
}

static void torque(uint8_t on)
{
    for (uint8_t c = 0; c < show.columns; c++) {
        servo_t *sv = servo_of(c);
        if (sv != NULL)
            servo_write(sv, REG_TORQUE_ENABLE, &on, 1);
    }
}

static void cue(uint8_t on)
{
    if (show.cue != on)
        hal_show_cue(on);
    show.cue = on;
}

/* serial order, as the board clock wraps: a is at or after b */
static uint8_t reached(uint32_t a, uint32_t b)
{
    return (int32_t)(a - b) >= 0;
}

uint8_t show_take(uint32_t now_us, uint32_t pulse_us)
{
    if (show.state == SHOW_NONE)
        return 0;
    if (!hal_trigger()) {
        show.pressed = 0;
        show.armed = 1;
    } else if (show.pressed < 2) {
        show.pressed++;
    }
    if (show.state == SHOW_READY) {
        if (show.pressed < 2 || !show.armed)
            return 0;
        show.armed = 0; /* released before it counts again: a held trigger is one press */
        torque(1); /* each holds where its horn is thought to be, then heads for row 0 */
        goals_of(0);
        show.at_us = pulse_us + SHOW_LEAD_IN_US / board.frame_us * board.frame_us; /* row 0 on a pulse start */
        show.state = SHOW_LEAD_IN;
        return 1;
    }
    if (show.state == SHOW_ENDING) {
        if (!reached(pulse_us, show.at_us))
            return 1;
        torque(0);
        show.state = SHOW_READY;
        return 0;
    }
    uint8_t stop = show.pressed >= 2 && show.armed; /* pressed again: the show ends now */
    uint32_t period = PERIOD_US, rows = ROWS, row = (pulse_us - show.at_us) / period;
    uint8_t restarted = 0;
    if (!stop && !reached(pulse_us, show.at_us))
        return 1; /* the lead-in: row 0 held */
    if (!stop && row >= rows && LOOP) {
        show.at_us += rows * period; /* the next pass starts where this one ended */
        row -= rows;
        restarted = 1;
        cue(0); /* low for a period, then high again at the next pass's sound */
    }
    if (stop || row >= rows) {
        show.armed = 0;
        cue(0);
        for (uint8_t c = 0; c < show.columns; c++) {
            servo_t *sv = servo_of(c);
            if (sv != NULL)
                servo_set_goal(sv, sv->s.neutral);
        }
        show.at_us = pulse_us + SHOW_ENDING_US;
        show.state = SHOW_ENDING;
        return 1;
    }
    show.state = SHOW_PLAYING;
    goals_of(row);
    /* the step nearest the sound's start raises the cue: within half a period of it */
    if (!restarted && reached(now_us + board.frame_us / 2, show.at_us + SOUND_AT_US))
        cue(1);
    return 1;
}
