/* What the core costs on the AVR itself, in CPU cycles: the bridge's busiest moments, timed with
 * Timer1 at the CPU clock and printed on USART0 as `name=cycles` (run in simavr by
 * tests/test_firmware_core.py, which holds them to the budgets the host's timeouts leave).
 * The HAL here is a fake like the host tests' (replies go to a buffer), so only the core is timed:
 * for the host, a reply can leave no sooner than the core has it. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <string.h>

#include "bridge.h"
#include "dxl.h"
#include "hal.h"
#include "servo.h"

#define FRAME_US 20000u

static volatile uint16_t overflows;
static uint32_t first_tx; /* cycle of the first reply byte since `mark` */
static uint16_t n_tx;

ISR(TIMER1_OVF_vect)
{
    overflows++;
}

static uint32_t cycles(void)
{
    uint8_t sreg = SREG;
    cli();
    uint16_t lo = TCNT1, hi = overflows;
    if ((TIFR1 & (1 << TOV1)) && lo < 0x8000u)
        hi++; /* the overflow came between the reads */
    SREG = sreg;
    return (uint32_t)hi << 16 | lo;
}

uint8_t hal_channel_count(void) { return BRIDGE_MAX_CHANNELS; }
uint32_t hal_frame_us(void) { return FRAME_US; }
void hal_pwm(uint8_t channel, uint16_t pulse_x16) { (void)channel; (void)pulse_x16; }
uint8_t hal_output_fault(uint8_t channel) { (void)channel; return 0; }
void hal_put(uint8_t byte)
{
    (void)byte;
    if (n_tx++ == 0)
        first_tx = cycles();
}
void hal_flush(void) {}
void hal_set_baud(uint8_t code) { (void)code; }
void hal_delay_2us(uint8_t n) { (void)n; }
void hal_service(void) {}
uint8_t hal_show_byte(uint32_t offset) { (void)offset; return 0xFF; }
uint32_t hal_show_size(void) { return 0; }
uint8_t hal_trigger(void) { return 0; }
void hal_show_cue(uint8_t on) { (void)on; }
uint32_t hal_ms(void) { return 0; }
void hal_clock(uint32_t *now_us, uint32_t *period_start_us) { *now_us = *period_start_us = 0; }
uint8_t hal_ee_read(uint16_t address) { (void)address; return 0xFF; } /* a new chip: defaults */
uint8_t hal_ee_ready(void) { return 0; }                                /* never saving */
void hal_ee_write(uint16_t address, uint8_t value) { (void)address; (void)value; }

static void uart_put(char c)
{
    while (!(UCSR0A & (1 << UDRE0))) {
    }
    UDR0 = (uint8_t)c;
}

/* names live in flash (PSTR): the ATmega328P's RAM is nearly all the bridge's */
static void report(const char *name, const char *suffix, uint32_t value)
{
    char digits[11];
    uint8_t n = 0;
    for (char c; (c = (char)pgm_read_byte(name)) != 0; name++)
        uart_put(c);
    for (char c; suffix && (c = (char)pgm_read_byte(suffix)) != 0; suffix++)
        uart_put(c);
    uart_put('=');
    do {
        digits[n++] = (char)('0' + value % 10);
        value /= 10;
    } while (value);
    while (n)
        uart_put(digits[--n]);
    uart_put('\n');
}

/* Feed a whole instruction packet; cycles from its last byte's arrival (the parser's last step) to
 * the first reply byte (first_tx) and to the end of the work. */
static uint8_t pkt[DXL_RX_MAX + 8]; /* the longest packet the bridge takes: header, ID, LEN, body */

static uint16_t packet(uint8_t id, uint8_t inst, const uint8_t *params, uint16_t n)
{
    uint16_t len = (uint16_t)(n + 3), k = 0;
    pkt[k++] = 0xFF;
    pkt[k++] = 0xFF;
    pkt[k++] = 0xFD;
    pkt[k++] = 0x00;
    pkt[k++] = id;
    pkt[k++] = (uint8_t)(len & 0xFF);
    pkt[k++] = (uint8_t)(len >> 8);
    pkt[k++] = inst;
    memcpy(pkt + k, params, n); /* the caller's parameters hold no FF FF FD: nothing to stuff */
    k = (uint16_t)(k + n);
    uint16_t crc = dxl_crc(0, pkt, k);
    pkt[k++] = (uint8_t)(crc & 0xFF);
    pkt[k++] = (uint8_t)(crc >> 8);
    return k;
}

static void run(const char *name, uint16_t k)
{
    for (uint16_t i = 0; i + 1 < k; i++)
        bridge_byte(pkt[i]);
    n_tx = 0;
    uint32_t t0 = cycles();
    bridge_byte(pkt[k - 1]);
    uint32_t t1 = cycles();
    report(name, NULL, t1 - t0);
    if (n_tx)
        report(name, PSTR("_first_reply"), first_tx - t0);
}

int main(void)
{
    UBRR0 = 0;
    UCSR0B = 1 << TXEN0;
    TCCR1A = 0;
    TCCR1B = 1 << CS10; /* the CPU clock */
    TIMSK1 = 1 << TOIE1;
    sei();
    bridge_init();
    static uint8_t p[DXL_RX_MAX]; /* parameters; static: the ATmega328P's stack is what the bridge leaves */
    uint8_t n = n_servos;
    report(PSTR("channels"), NULL, n);

    /* torque on everywhere (a broadcast WRITE), so the goals move every channel */
    uint8_t on[3] = {64, 0, 1};
    run(PSTR("write_torque_all"), packet(0xFE, 0x03, on, 3));

    /* SYNC WRITE of every goal: the control loop's first packet each cycle */
    p[0] = 116, p[1] = 0, p[2] = 4, p[3] = 0;
    for (uint8_t i = 0; i < n; i++) {
        uint8_t *q = p + 4 + 5 * i;
        q[0] = (uint8_t)(i + 1), q[1] = (uint8_t)(0x00 + 16 * i), q[2] = 0x09, q[3] = 0, q[4] = 0;
    }
    run(PSTR("sync_write_goals"), packet(0xFE, 0x83, p, (uint16_t)(4 + 5 * n)));

    /* a PWM period: every channel steps its trajectory and estimate, one at a time (the longest
     * step is how long the host's bytes may wait for the main loop) */
    uint32_t t0 = cycles(), longest = 0;
    bridge_frames_begin(1);
    for (;;) {
        uint32_t a = cycles();
        if (!bridge_frame_step())
            break;
        uint32_t d = cycles() - a;
        longest = d > longest ? d : longest;
    }
    report(PSTR("frame_all_moving"), NULL, cycles() - t0);
    report(PSTR("frame_longest_channel"), NULL, longest);

    /* a timed frame (play time and goal per channel: 9 bytes each) for as many channels as one
     * packet carries (10 of the ATmega328P's 104-byte packets), then the motion step that applies
     * it: its goals are written before the first channel steps, while the host's bytes wait */
    uint8_t m = (uint8_t)((DXL_RX_MAX - 7) / 9 < n ? (DXL_RX_MAX - 7) / 9 : n);
    p[0] = 148, p[1] = 0, p[2] = 8, p[3] = 0;
    for (uint8_t i = 0; i < m; i++) {
        uint8_t *q = p + 4 + 9 * i;
        q[0] = (uint8_t)(i + 1), q[1] = 0x20, q[2] = 0x4E, q[3] = 0, q[4] = 0; /* at 20 000 µs */
        q[5] = (uint8_t)(0x40 + 16 * i), q[6] = 0x08, q[7] = 0, q[8] = 0;
    }
    report(PSTR("timed_channels"), NULL, m);
    run(PSTR("sync_write_timed"), packet(0xFE, 0x83, p, (uint16_t)(4 + 9 * m)));
    t0 = cycles();
    bridge_frames_begin(1); /* the clock here reads 0: the frame is for the next period */
    report(PSTR("frame_timed_apply"), NULL, cycles() - t0);
    while (bridge_frame_step()) {
    }

    /* SYNC READ of the driver's state block (Hardware Error Status 70 .. Present Temperature 146 is
     * what it widens to at most; 120..147 is its usual block) from every channel */
    p[0] = 120, p[1] = 0, p[2] = 28, p[3] = 0;
    for (uint8_t i = 0; i < n; i++)
        p[4 + i] = (uint8_t)(i + 1);
    run(PSTR("sync_read_state"), packet(0xFE, 0x82, p, (uint16_t)(4 + n)));
    p[0] = 70, p[1] = 0, p[2] = 77, p[3] = 0;
    run(PSTR("sync_read_wide"), packet(0xFE, 0x82, p, (uint16_t)(4 + n)));

    /* the two halves of one channel's answer: the table read, the status packet */
    uint8_t block[28];
    t0 = cycles();
    servo_read(&servos[0], 120, 28, block);
    report(PSTR("table_read_state"), NULL, cycles() - t0);
    t0 = cycles();
    dxl_send_status(hal_put, 1, 0, block, 28);
    report(PSTR("status_packet_state"), NULL, cycles() - t0);
    t0 = cycles();
    volatile uint16_t crc = dxl_crc(0, block, 28);
    (void)crc;
    report(PSTR("crc_28_bytes"), NULL, cycles() - t0);

    /* one READ and a PING: a probe, a scan */
    uint8_t rd[4] = {132, 0, 4, 0};
    run(PSTR("read_position"), packet(1, 0x02, rd, 4));
    run(PSTR("ping"), packet(1, 0x01, NULL, 0));

    while (!(UCSR0A & (1 << TXC0))) {
    }
    cli();
    sleep_cpu(); /* interrupts off: simavr stops here */
    for (;;) {
    }
}
