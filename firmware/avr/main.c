/* The firmware's main loop, the same on both boards: bytes from the host to the protocol, a
 * motion step per PWM period (a channel at a time, between the host's bytes), output service,
 * settings saved in the background, and idle sleep (every interrupt wakes it: UART, the 1 kHz
 * tick, the PWM timer). */
#include <avr/interrupt.h>
#include <avr/sleep.h>

#include "board.h"
#include "bridge.h"

uint8_t board_background(void)
{
    bridge_frames_begin(pwm_frames_take());
    if (bridge_frame_step())
        return 1; /* one channel's motion step, then the host's bytes again */
    pwm_service();
    return 0;
}

void hal_service(void)
{
    while (board_background()) {
    }
}

int main(void)
{
    common_init();
    pwm_init();
    bridge_init();
    set_sleep_mode(SLEEP_MODE_IDLE);
    sei();
    for (;;) {
        int16_t c;
        while ((c = common_rx()) >= 0)
            bridge_byte((uint8_t)c);
        if (board_background())
            continue;
        bridge_idle();
        cli();
        if (!common_rx_pending() && !pwm_busy()) {
            sleep_enable();
            sei(); /* the instruction after SEI still runs first: no wake-up is lost */
            sleep_cpu();
            sleep_disable();
        }
        sei();
    }
}
