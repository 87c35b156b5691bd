/* The bridge: every PWM channel of the board answers Protocol 2.0 as one servo ID. This is the
 * core's entry point for a target's main loop (and for the host tests): bytes in, PWM periods
 * elapsed, idle time for saving settings. */
#ifndef BRIDGE_H
#define BRIDGE_H

#include <stdint.h>

#include "servo.h"

#ifndef BRIDGE_MAX_CHANNELS
#define BRIDGE_MAX_CHANNELS 18
#endif

/* EEPROM layout: a board block (magic, layout version, baud, CRC) then one record per channel
 * (the settings, CRC-16). A record whose CRC does not match is replaced by that channel's defaults. */
#define EE_MAGIC0 'A'
#define EE_MAGIC1 'F'
#define EE_LAYOUT 1
#define EE_BOARD_SIZE 6
#define EE_RECORD_SIZE (sizeof(servo_settings_t) + 2)
#define EE_RECORD(ch) (EE_BOARD_SIZE + (uint16_t)(ch) * EE_RECORD_SIZE)
#define DEFAULT_BAUD 3 /* 1 Mbps */

extern servo_t servos[BRIDGE_MAX_CHANNELS];
extern uint8_t n_servos;

void bridge_init(void);            /* settings from EEPROM (or defaults), outputs off */
servo_t *bridge_servo(uint8_t id); /* the channel that answers as `id`, or NULL */
void bridge_byte(uint8_t byte);    /* one byte from the host */
void bridge_frames(uint8_t n);     /* n PWM periods have begun since the last call: every channel steps */
/* The same a channel at a time, so a main loop can take the host's bytes in between (a step of
 * every channel at once would keep them waiting longer than the UART's queue holds at 1 Mbps). */
void bridge_frames_begin(uint8_t n);
uint8_t bridge_frame_step(void);   /* steps the next channel; 0 when none was due */
uint8_t bridge_idle(void);         /* save changed settings, a byte at a time; 1 while saving */

#endif
