/*
 * LFTRIG/1 trigger board firmware for an ATmega328p at 16 MHz (Arduino Uno / Nano class).
 *
 * Copyright (c) the lightfield-rig authors. MIT licence (the project's, see pyproject.toml).
 *
 * The protocol is the host driver's (rig/drivers/trigger.py, docs/drivers-trigger.md); in short: 115200 8N1 ASCII
 * lines, the banner `LFTRIG 1.0` after every reset, and every command answered by data lines then `OK` or
 * `ERR <code> <text>`. Pulses are reported as `P <id> <board_time_us>[ <dt_us> ...]`: consecutive ids from <id>, the
 * first pulse's time, then each next pulse's time as the difference from the one before. A line carries up to
 * BATCH_MAX pulses and is sent as soon as the serial line is idle, so at low rates every pulse has its own line and at
 * high rates the reports batch themselves to fit the link.
 *
 * Timing: Timer1 runs free at F_CPU / 8 = 2 MHz (0.5 us ticks), extended to a 48-bit clock in software: the board
 * time (ticks / 2 = microseconds since reset). Compare B (no pin) interrupts every quarter of the 16-bit count, so the
 * count is sampled often enough that every wrap is seen (no overflow interrupt is relied on: simavr 1.6 was seen to
 * lose one), and every edge is handed to the compare unit while it is less than a count's span ahead. Each edge of a
 * pulse is made by the output-compare hardware on OC1A (PB1, Arduino D9) at the exact tick; the ISR only schedules
 * the next edge. A train's k-th pulse rises at t_arm + floor(k * 2e9 / rate_mHz) ticks (an exact rate, no
 * accumulated rounding).
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <stdint.h>
#include <string.h>

#define BANNER "LFTRIG 1.0"
#define BAUD_UBRR 16          /* 115200 baud with U2X0 at 16 MHz (117647 baud, +2.1 %, as an Uno's bootloader) */
#define LINE_MAX 64           /* a longer command line is ERR 4 */
#ifndef BATCH_MAX
#define BATCH_MAX 8           /* pulses per report line (1: one line per pulse, for measurements) */
#endif
#define PULSE_RING 32         /* pulses waiting to be reported (a power of two) */
#define TX_RING 256           /* a power of two */
#define RX_RING 128           /* a power of two */
#define REPORT_WHEN_TX_BELOW 4 /* bytes still queued: report pulses only when the line is (nearly) idle */
#define TICKS_PER_US 2
#define ARM_WINDOW 49000u     /* ticks: an edge is handed to the compare unit once it is this close (< 65536 - 0x4000) */
#define EDGE_MARGIN 48        /* ticks: an edge closer than this to now is moved to now + this (24 us) */
#define PULSE_DELAY 100       /* ticks from a PULSE command to its rising edge (50 us) */
#define RATE_MIN_MHZ 100UL    /* 0.1 Hz */
#define RATE_MAX_MHZ 1000000UL /* 1000 Hz */
#define WIDTH_MIN_US 100UL    /* shorter widths cannot be kept exactly: other interrupts can hold up the fall's ISR */
#define WIDTH_MAX_US 100000UL
#define GAP_MIN_US 50UL       /* the low time a pulse train keeps between pulses (width <= period - this) */
#define TRIGGER_PINS _BV(PB1)
#define COM_TOGGLE _BV(COM1A0)

typedef uint64_t ticks_t;
enum { EDGE_NONE, EDGE_WAIT, EDGE_RISE, EDGE_FALL };

/* --- shared with the interrupts ------------------------------------------------------------------------------ */
static volatile uint32_t clock_high;    /* bits 16..47 of the tick clock */
static volatile uint16_t clock_last;    /* the count when the clock was last read (a smaller one: it wrapped) */
static volatile uint8_t edge;           /* what the compare unit (or the overflow ISR) waits for */
static volatile ticks_t edge_at;        /* the tick of that edge */
static volatile uint8_t train;          /* 1 while ARMed */
static volatile uint32_t next_id;       /* the id the next pulse gets */
static volatile ticks_t ring_ticks[PULSE_RING];
static volatile uint32_t ring_ids[PULSE_RING];
static volatile uint8_t ring_head, ring_count;
static uint32_t width_ticks;
static ticks_t train_at;                /* the nominal tick of the train's latest rise */
static uint32_t period_q, period_r, rate_mhz, period_frac;  /* period = 2e9 / rate_mhz ticks = q + r / rate_mhz */

static volatile uint8_t tx_buf[TX_RING];
static volatile uint8_t tx_head, tx_tail;
static volatile uint8_t rx_buf[RX_RING];
static volatile uint8_t rx_head, rx_tail;

/* --- the clock ----------------------------------------------------------------------------------------------- */
static ticks_t now_locked(void) {  /* interrupts off; called at least every quarter count (compare B) */
    uint16_t low = TCNT1;
    if (low < clock_last) clock_high++;
    clock_last = low;
    return ((ticks_t)clock_high << 16) | low;
}

static ticks_t now_ticks(void) {
    uint8_t sreg = SREG;
    cli();
    ticks_t now = now_locked();
    SREG = sreg;
    return now;
}

/* --- edges (interrupts off) ---------------------------------------------------------------------------------- */
static void record_pulse(ticks_t at) {
    if (ring_count < PULSE_RING) {
        uint8_t slot = (ring_head + ring_count) & (PULSE_RING - 1);
        ring_ticks[slot] = at;
        ring_ids[slot] = next_id;
        ring_count++;
    }  /* else: the report is lost (the id gap tells the host), the pulse was not */
    next_id++;
}

/* Hand the edge at `edge_at` to the compare unit: the output pins toggle at that tick without the CPU.
 *
 * Toggle mode, and PORTB1 kept equal to the pin's level: on the chip, PORTB does not drive a pin whose compare
 * output is enabled, and a disconnected pin (TCCR1A = 0, between pulses) follows PORTB = low. simavr 1.6 needs both:
 * it "toggles" to the complement of the PORTB bit, and in set/clear modes it also changes the pin at every timer
 * overflow (a fast-PWM rule it applies in normal mode too), which toggle mode does not do. */
static void arm_compare(void) {
    ticks_t now = now_locked();
    if ((int64_t)(edge_at - now) < EDGE_MARGIN) edge_at = now + EDGE_MARGIN;  /* late (ISR latency): a bit later */
    TCCR1A = COM_TOGGLE;
    OCR1A = (uint16_t)(edge_at - 1);  /* the output changes on the tick after the match */
    TIFR1 = _BV(OCF1A);
}

static void schedule_rise(void) {
    ticks_t now = now_locked();
    if ((int64_t)(edge_at - now) < (int64_t)ARM_WINDOW) {
        edge = EDGE_RISE;
        arm_compare();
    } else {
        edge = EDGE_WAIT;  /* too far for the 16-bit compare: the overflow ISR arms it when it comes near */
    }
}

static void next_train_rise(void) {
    train_at += period_q;
    period_frac += period_r;
    if (period_frac >= rate_mhz) {
        period_frac -= rate_mhz;
        train_at++;
    }
    edge_at = train_at;
}

static void on_edge(void) {
    if (edge == EDGE_RISE) {
        record_pulse(edge_at);  /* the tick the pins rose at */
        PORTB |= TRIGGER_PINS;
        edge_at += width_ticks;
        edge = EDGE_FALL;
        arm_compare();
    } else if (edge == EDGE_FALL) {
        PORTB &= ~TRIGGER_PINS;  /* before the pins are disconnected from the compare unit: no glitch */
        TCCR1A = 0;
        edge = EDGE_NONE;
        if (train) {
            next_train_rise();
            schedule_rise();
        }
    }
}

ISR(TIMER1_COMPA_vect) {
    if (edge == EDGE_RISE || edge == EDGE_FALL) on_edge();
}

ISR(TIMER1_COMPB_vect) {  /* every quarter count: the clock sees every wrap; a waiting edge is armed in time */
    OCR1B = (uint16_t)(now_locked() + 0x4000);
    if (edge == EDGE_WAIT) schedule_rise();
}

/* --- serial -------------------------------------------------------------------------------------------------- */
ISR(USART_RX_vect) {
    uint8_t byte = UDR0;
    uint8_t next = (rx_head + 1) & (RX_RING - 1);
    if (next != rx_tail) {
        rx_buf[rx_head] = byte;
        rx_head = next;
    }
}

ISR(USART_UDRE_vect) {
    if (tx_head == tx_tail) {
        UCSR0B &= ~_BV(UDRIE0);
        return;
    }
    UDR0 = tx_buf[tx_tail];
    tx_tail = (tx_tail + 1) & (TX_RING - 1);
}

static uint8_t tx_queued(void) { return (uint8_t)(tx_head - tx_tail) & (TX_RING - 1); }

static void put_char(char c) {
    uint8_t next = (tx_head + 1) & (TX_RING - 1);
    while (next == tx_tail) {
    }  /* full: the UDRE interrupt drains it */
    tx_buf[tx_head] = (uint8_t)c;
    tx_head = next;
    UCSR0B |= _BV(UDRIE0);
}

static void put_text(const char *text) {
    while (*text) put_char(*text++);
}

static void put_u64(uint64_t value) {
    static const uint64_t powers[] = {10000000000000000000ULL, 1000000000000000000ULL, 100000000000000000ULL,
                                      10000000000000000ULL, 1000000000000000ULL, 100000000000000ULL,
                                      10000000000000ULL, 1000000000000ULL, 100000000000ULL, 10000000000ULL,
                                      1000000000ULL, 100000000ULL, 10000000ULL, 1000000ULL, 100000ULL, 10000ULL,
                                      1000ULL, 100ULL, 10ULL, 1ULL};
    uint8_t started = 0;
    for (uint8_t i = 0; i < sizeof powers / sizeof powers[0]; i++) {
        char digit = '0';
        while (value >= powers[i]) {
            value -= powers[i];
            digit++;
        }
        if (digit != '0' || started || i == sizeof powers / sizeof powers[0] - 1) {
            put_char(digit);
            started = 1;
        }
    }
}

static void put_line_end(void) { put_text("\r\n"); }

/* One report line of up to BATCH_MAX pulses of consecutive ids from the ring (`force`: even while the line is busy). */
static uint8_t report_pulses(uint8_t force) {
    ticks_t times[BATCH_MAX] = {0};
    uint32_t first;
    uint8_t count;
    if (!force && tx_queued() >= REPORT_WHEN_TX_BELOW) return 0;
    cli();
    first = ring_ids[ring_head];
    for (count = 0; count < ring_count && count < BATCH_MAX; count++) {
        uint8_t slot = (ring_head + count) & (PULSE_RING - 1);
        if (ring_ids[slot] != first + count) break;  /* after a lost report: the next line starts there */
        times[count] = ring_ticks[slot];
    }
    ring_head = (ring_head + count) & (PULSE_RING - 1);
    ring_count -= count;
    sei();
    if (!count) return 0;
    put_text("P ");
    put_u64(first);
    put_char(' ');
    uint64_t previous = times[0] / TICKS_PER_US;
    put_u64(previous);
    for (uint8_t i = 1; i < count; i++) {
        uint64_t us = times[i] / TICKS_PER_US;
        put_char(' ');
        put_u64(us - previous);
        previous = us;
    }
    put_line_end();
    return count;
}

static void flush_reports(void) {
    while (report_pulses(1)) {
    }
}

/* --- commands ------------------------------------------------------------------------------------------------ */
static void set_rate(uint32_t mhz) {
    rate_mhz = mhz;
    period_q = 2000000000UL / mhz;
    period_r = 2000000000UL % mhz;
}

static uint32_t period_us(void) { return (uint32_t)(1000000000ULL / rate_mhz); }  /* floor */

static void defaults(void) {
    set_rate(30000);
    width_ticks = 100 * TICKS_PER_US;
}

static void answer_ok(void) {
    flush_reports();  /* every pulse that fired before the OK is reported before it */
    put_text("OK\r\n");
}

static void answer_error(char code) {
    static const char *const texts[] = {"unknown command", "bad value", "busy (armed)", "line too long"};
    flush_reports();
    put_text("ERR ");
    put_char(code);
    put_char(' ');
    put_text(texts[code - '1']);
    put_line_end();
}

/* "123", "0.5", "30.000" -> thousandths; 0 for anything else (or more than three decimals, or too big). */
static uint32_t parse_milli(const char *text) {
    uint32_t value = 0;
    uint8_t digits = 0, decimals = 0, point = 0;
    for (; *text; text++) {
        if (*text == '.' && !point) {
            point = 1;
        } else if (*text >= '0' && *text <= '9') {
            if (point && ++decimals > 3) return 0;
            if (value > 400000000UL) return 0;
            value = value * 10 + (uint32_t)(*text - '0');
            digits++;
        } else {
            return 0;
        }
    }
    if (!digits) return 0;
    while (decimals++ < 3) {
        if (value > 400000000UL) return 0;
        value *= 10;
    }
    return value;
}

static void status(void) {
    ticks_t now = now_ticks();
    cli();
    uint32_t id = next_id;
    uint8_t armed = train;
    sei();
    flush_reports();
    put_text(armed ? "S armed " : "S idle ");
    put_u64(rate_mhz / 1000);
    put_char('.');
    uint32_t fraction = rate_mhz % 1000;
    put_char('0' + fraction / 100);
    put_char('0' + fraction / 10 % 10);
    put_char('0' + fraction % 10);
    put_char(' ');
    put_u64(width_ticks / TICKS_PER_US);
    put_char(' ');
    put_u64(id);
    put_char(' ');
    put_u64(now / TICKS_PER_US);
    put_line_end();
    answer_ok();
}

static void clock_start(void) {
    cli();
    TCCR1B = 0;
    TCCR1A = 0;
    TCNT1 = 0;
    clock_high = 0;
    clock_last = 0;
    OCR1B = 0x4000;
    TIFR1 = _BV(TOV1) | _BV(OCF1A) | _BV(OCF1B);
    TIMSK1 = _BV(OCIE1A) | _BV(OCIE1B);
    TCCR1B = _BV(CS11);  /* normal mode, clk / 8 */
    sei();
}

static void restart(void) {
    cli();
    train = 0;
    edge = EDGE_NONE;
    TCCR1A = 0;
    PORTB &= ~TRIGGER_PINS;
    ring_count = 0;
    ring_head = 0;
    next_id = 1;
    defaults();
    sei();
    clock_start();
    put_text(BANNER "\r\n");
}

static void command(char *line) {
    char *argument = strchr(line, ' ');
    if (argument) {
        *argument++ = 0;
        while (*argument == ' ') argument++;
        char *end = argument + strlen(argument);
        while (end > argument && end[-1] == ' ') *--end = 0;
        if (!*argument) argument = NULL;
    }
    if (!strcmp(line, "RATE") || !strcmp(line, "WIDTH")) {
        uint32_t milli = argument ? parse_milli(argument) : 0;
        if (train) return answer_error('3');
        if (line[0] == 'R') {
            if (milli < RATE_MIN_MHZ || milli > RATE_MAX_MHZ) return answer_error('2');
            if (width_ticks / TICKS_PER_US + GAP_MIN_US > (uint32_t)(1000000000ULL / milli)) return answer_error('2');
            set_rate(milli);
        } else {
            if (!milli || milli % 1000) return answer_error('2');
            uint32_t us = milli / 1000;
            if (us < WIDTH_MIN_US || us > WIDTH_MAX_US || us + GAP_MIN_US > period_us()) return answer_error('2');
            width_ticks = us * TICKS_PER_US;
        }
        return answer_ok();
    }
    uint8_t known = !strcmp(line, "?") || !strcmp(line, "ARM") || !strcmp(line, "STOP") || !strcmp(line, "PULSE") ||
                    !strcmp(line, "RESET");
    if (!known) return answer_error('1');
    if (argument) return answer_error('2');
    if (!strcmp(line, "?")) return status();
    if (!strcmp(line, "ARM")) {
        while (!train && edge != EDGE_NONE) {
        }  /* a single pulse still on its way (at most its width) */
        cli();
        if (!train) {
            train = 1;
            period_frac = 0;
            train_at = now_locked();
            next_train_rise();
            schedule_rise();
        }
        sei();
        return answer_ok();
    }
    if (!strcmp(line, "STOP")) {
        cli();
        train = 0;
        if (edge == EDGE_WAIT || (edge == EDGE_RISE && !(TIFR1 & _BV(OCF1A)))) {
            TCCR1A = 0;  /* the next rise is called off before it happens */
            edge = EDGE_NONE;
        }  /* a rise that already happened (its ISR pending) or a pulse that is high ends normally */
        sei();
        while (edge != EDGE_NONE) {
        }  /* the last pulse's fall (at most the width) */
        return answer_ok();
    }
    if (!strcmp(line, "PULSE")) {
        if (train) return answer_error('3');
        while (edge != EDGE_NONE) {
        }  /* the previous single pulse first */
        cli();
        edge_at = now_locked() + PULSE_DELAY;
        edge = EDGE_RISE;
        arm_compare();
        sei();
        return answer_ok();
    }
    restart();  /* RESET */
}

int main(void) {
    DDRB |= TRIGGER_PINS;
    PORTB &= ~TRIGGER_PINS;
    UCSR0A = _BV(U2X0);  /* before UBRR0: simavr takes the baud rate (and U2X0) when UBRR0L is written */
    UBRR0H = 0;
    UBRR0L = BAUD_UBRR;
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);  /* 8N1 */
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
    restart();

    char line[LINE_MAX + 1];
    uint8_t length = 0, too_long = 0;
    for (;;) {
        report_pulses(0);
        if (rx_head == rx_tail) continue;
        char c = (char)rx_buf[rx_tail];
        rx_tail = (rx_tail + 1) & (RX_RING - 1);
        if (c == '\n' || c == '\r') {
            line[length] = 0;
            if (too_long) {
                answer_error('4');
            } else if (length) {
                command(line);
            }
            length = 0;
            too_long = 0;
        } else if (length < LINE_MAX) {
            line[length++] = c;
        } else {
            too_long = 1;
        }
    }
}
