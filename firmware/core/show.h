/* Standalone shows: a baked plan's servo goals written into the board's flash beside the firmware
 * (`animaface bake SHOW --out show.hex --board mega|uno`, then avrdude without erasing), played on a
 * trigger input with no computer attached. docs/firmware.md, "Standalone shows".
 *
 * The show area (hal_show_byte), little endian:
 *    0  'A' 'F' 'S' '1'
 *    4  u8  columns: servos in the show (1..BRIDGE_MAX_CHANNELS)
 *    5  u8  flags: bit 0 loop (play again from the first row at the end, until power-off)
 *    6  u16 0
 *    8  u32 period_us: one row's time (1 ms .. 1 s)
 *   12  u32 rows
 *   16  u32 sound_at_us: when, after row 0, the show's sound starts (the cue output rises)
 *   20  u8  id[columns]: the servo ID of each column (a channel's ID, as the head profile has it)
 *   ..  u16 goal[rows][columns]: Goal Position ticks, checked against each channel's limits as a
 *       WRITE of it is
 *   ..  u16 CRC-16 (Protocol 2.0's) of everything before it
 * A show is checked once at power-on; an area that fails (erased, damaged, too big for the board,
 * an ID no channel has) is no show: the trigger does nothing and show_state reads 0. */
#ifndef SHOW_H
#define SHOW_H

#include <stdint.h>

enum { SHOW_NONE = 0, SHOW_READY = 1, SHOW_LEAD_IN = 2, SHOW_PLAYING = 3, SHOW_ENDING = 4 };

#define SHOW_HEADER 20
#define SHOW_LEAD_IN_US 1000000UL /* torque on, to the first row at the speed limit, before row 0 (in
                                    * whole PWM periods: row 0 shows on a pulse start) */
#define SHOW_ENDING_US 1000000UL  /* to neutral at the speed limit, then torque off */

uint8_t show_load(void);           /* check the area: SHOW_READY or SHOW_NONE */
uint8_t show_state(void);
uint32_t show_rows(void);
/* The motion step at `now_us` for the pulses that start at `pulse_us`: the trigger read (two steps
 * in a row, after it was released), the goals of the row due then set, the cue output raised at
 * the step nearest the sound's start. Returns nonzero while a show runs (the bridge counts it as
 * the host: the watchdog stays quiet). */
uint8_t show_take(uint32_t now_us, uint32_t pulse_us);

#endif
