/*
 * trigger_board_harness: an Arduino Uno running the LFTRIG trigger firmware (firmware/trigger/) in simavr.
 *
 * The board side of tests/firmware/test_trigger_firmware.py, on the patterns of grbl_board.c:
 *   - UART0 on a pseudo-terminal (simavr's uart_pty); the slave's path is printed as "pty <path>".
 *   - The Uno's auto-reset from DTR, modelled from the slave's open/close events (inotify) and its HUPCL flag: an
 *     open while "DTR" is down resets the AVR, which is then held for --boot-ms (the bootloader) while whatever the
 *     host sent is lost. pyserial cannot set DTR on a pty, hence the model.
 *   - The trigger output OC1A (PB1, Arduino D9), and PB2 (D10, OC1B's pin, which must stay low): every change of
 *     level is recorded with the simulated cycle it happened at (16 cycles per microsecond), as a logic analyser on
 *     the pins would see it.
 *   - Real-time pacing: simulated cycles never run ahead of the wall clock at 16 MHz.
 * simavr 1.6 notes: uart_pty_stop can hang in pthread_join, so the harness exits without it.
 *
 * Commands on standard input (one per line), answers on standard output:
 *   edges    -> "edge <pin> <level> <cycle>" for every change since the last `edges`, then "edges <count>"
 *   cycle    -> "cycle <now> <cycle of the last reset> <resets>"
 *   reset    -> the reset button (as a DTR reset)
 *   quit     exit
 *
 * Usage: trigger_board_harness FIRMWARE.elf [--boot-ms MS]
 */
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/inotify.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <simavr/avr_ioport.h>
#include <simavr/avr_uart.h>
#include <simavr/parts/uart_pty.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>
#include <simavr/sim_io.h>

DEFINE_FIFO(uint8_t, uart_pty_fifo);  // static accessors for uart_pty's fifos

#define F_CPU_HZ 16000000ULL
#define N_PINS 2
static const int trigger_bits[N_PINS] = {1, 2};  // PB1 = OC1A (D9, the trigger), PB2 = OC1B's pin (D10)

static avr_t *avr;
static uart_pty_t uart;
static int slave_fd = -1;
static int notify_fd = -1;
static long boot_ms = 300;
static int dtr_up = 0;
static int hupcl = 1;
static int client_opens = 0;
static int resets = 0;
static uint64_t reset_cycle = 0;
static int holding = 0;  // the AVR is held in reset (the bootloader) until the wall clock passes hold_until_wall
static double hold_until_wall = 0;

typedef struct {
    uint8_t pin;
    uint8_t level;
    uint64_t cycle;
} edge_t;

static edge_t *edges = NULL;
static size_t edge_count = 0, edge_capacity = 0;
static int level[N_PINS];

static double wall_now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + ts.tv_nsec * 1e-9;
}

static void on_pin(struct avr_irq_t *irq, uint32_t value, void *param) {
    int pin = (int)(intptr_t)param;
    int high = (value & 1) != 0;
    if (high == level[pin]) return;  // simavr also notifies unchanged levels
    level[pin] = high;
    if (edge_count == edge_capacity) {
        edge_capacity = edge_capacity ? edge_capacity * 2 : 4096;
        edges = realloc(edges, edge_capacity * sizeof *edges);
        if (!edges) {
            fprintf(stderr, "trigger_board_harness: out of memory for edges\n");
            _exit(1);
        }
    }
    edges[edge_count++] = (edge_t){(uint8_t)pin, (uint8_t)high, avr->cycle};
}

static void reset_board(void) {
    avr_reset(avr);
    resets++;
    reset_cycle = avr->cycle;
    hold_until_wall = wall_now() + boot_ms / 1000.0;
    holding = 1;
    printf("reset %d %llu\n", resets, (unsigned long long)reset_cycle);
}

static void end_boot_hold(void) {
    tcflush(slave_fd, TCOFLUSH);  // what the host sent while the bootloader ran never reached the firmware
    while (!uart_pty_fifo_isempty(&uart.pty.out)) uart_pty_fifo_read(&uart.pty.out);
    holding = 0;
}

static void watch_port(void) {
    char buffer[4096] __attribute__((aligned(__alignof__(struct inotify_event))));
    ssize_t length = read(notify_fd, buffer, sizeof buffer);
    for (char *p = buffer; length > 0 && p < buffer + length;) {
        struct inotify_event *event = (struct inotify_event *)p;
        if (event->mask & IN_OPEN) {
            if (client_opens == 0) tcflush(slave_fd, TCIFLUSH);
            client_opens++;
            printf("open %d dtr %d\n", client_opens, dtr_up);
            if (!dtr_up) {
                dtr_up = 1;
                reset_board();
            }
        }
        if (event->mask & (IN_CLOSE_WRITE | IN_CLOSE_NOWRITE)) {
            if (client_opens > 0) client_opens--;
            if (client_opens == 0 && hupcl) dtr_up = 0;
            printf("close %d dtr %d\n", client_opens, dtr_up);
        }
        p += sizeof(struct inotify_event) + event->len;
    }
}

static int command(const char *line) {
    char what[16] = "";
    if (sscanf(line, "%15s", what) != 1) return 1;
    if (!strcmp(what, "edges")) {
        for (size_t i = 0; i < edge_count; i++)
            printf("edge %d %d %llu\n", edges[i].pin, edges[i].level, (unsigned long long)edges[i].cycle);
        printf("edges %zu\n", edge_count);
        edge_count = 0;
    } else if (!strcmp(what, "cycle")) {
        printf("cycle %llu %llu %d\n", (unsigned long long)avr->cycle, (unsigned long long)reset_cycle, resets);
    } else if (!strcmp(what, "reset")) {
        reset_board();
    } else if (!strcmp(what, "quit")) {
        return 0;
    } else {
        printf("error unknown command %s\n", what);
    }
    return 1;
}

static int read_commands(void) {
    static char line[256];
    static size_t used = 0;
    ssize_t n = read(STDIN_FILENO, line + used, sizeof line - 1 - used);
    if (n == 0) return 0;  // standard input closed: the test is gone
    if (n < 0) return 1;
    used += (size_t)n;
    line[used] = 0;
    char *end;
    while ((end = strchr(line, '\n')) != NULL) {
        *end = 0;
        if (!command(line)) return 0;
        size_t rest = used - (size_t)(end + 1 - line);
        memmove(line, end + 1, rest);
        used = rest;
        line[used] = 0;
    }
    if (used == sizeof line - 1) used = 0;
    return 1;
}

int main(int argc, char **argv) {
    for (int i = 2; i < argc; i++) {
        if (!strcmp(argv[i], "--boot-ms") && i + 1 < argc) {
            boot_ms = atol(argv[++i]);
        } else {
            argc = 0;
        }
    }
    if (argc < 2) {
        fprintf(stderr, "usage: trigger_board_harness FIRMWARE.elf [--boot-ms MS]\n");
        return 2;
    }
    setvbuf(stdout, NULL, _IOLBF, 0);
    elf_firmware_t firmware;
    memset(&firmware, 0, sizeof firmware);
    if (elf_read_firmware(argv[1], &firmware) != 0) {
        fprintf(stderr, "trigger_board_harness: cannot read the firmware ELF %s\n", argv[1]);
        return 1;
    }
    avr = avr_make_mcu_by_name("atmega328p");
    if (!avr) {
        fprintf(stderr, "trigger_board_harness: simavr has no atmega328p\n");
        return 1;
    }
    avr_init(avr);
    avr->frequency = F_CPU_HZ;
    avr_load_firmware(avr, &firmware);
    avr->frequency = F_CPU_HZ;
    uart_pty_init(avr, &uart);
    uart_pty_connect(&uart, '0');
    for (int i = 0; i < N_PINS; i++)
        avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), trigger_bits[i]), on_pin,
                                (void *)(intptr_t)i);

    slave_fd = open(uart.pty.slavename, O_RDWR | O_NOCTTY | O_NONBLOCK);
    notify_fd = inotify_init1(IN_NONBLOCK);
    if (slave_fd < 0 || notify_fd < 0 ||
        inotify_add_watch(notify_fd, uart.pty.slavename, IN_OPEN | IN_CLOSE_WRITE | IN_CLOSE_NOWRITE) < 0) {
        fprintf(stderr, "trigger_board_harness: cannot watch %s: %s\n", uart.pty.slavename, strerror(errno));
        return 1;
    }
    struct termios tio;  // a USB serial port's default: DTR drops on the last close
    tcgetattr(slave_fd, &tio);
    tio.c_cflag |= HUPCL;
    tcsetattr(slave_fd, TCSANOW, &tio);
    fcntl(STDIN_FILENO, F_SETFL, fcntl(STDIN_FILENO, F_GETFL) | O_NONBLOCK);

    reset_board();  // power-up: the banner goes to a port nobody has open yet (lost)
    holding = 0;
    while (avr->cycle < reset_cycle + F_CPU_HZ / 20) avr_run(avr);  // 50 ms
    usleep(20000);
    tcflush(slave_fd, TCIFLUSH);
    printf("pty %s\n", uart.pty.slavename);

    double wall_start = wall_now();
    uint64_t cycle_start = avr->cycle;
    uint64_t next_check = avr->cycle;
    for (;;) {
        if (avr->cycle >= next_check || holding) {
            struct termios now_tio;
            int seen = client_opens > 0 && tcgetattr(slave_fd, &now_tio) == 0 ? (now_tio.c_cflag & HUPCL) != 0 : -1;
            struct pollfd fds[2] = {{STDIN_FILENO, POLLIN, 0}, {notify_fd, POLLIN, 0}};
            int events = poll(fds, 2, 0) > 0 && (fds[1].revents & POLLIN);
            if (!events && seen >= 0) hupcl = seen;
            if (events) watch_port();
            if ((fds[0].revents & (POLLIN | POLLHUP)) && !read_commands()) break;
            if (client_opens == 0) tcflush(slave_fd, TCIFLUSH);  // nobody listens: the bytes are lost
            if (holding) {
                if (wall_now() < hold_until_wall) {
                    usleep(1000);
                    continue;
                }
                end_boot_hold();
                wall_start = wall_now();
                cycle_start = avr->cycle;
            }
            double ahead = (double)(avr->cycle - cycle_start) / F_CPU_HZ - (wall_now() - wall_start);
            if (ahead > 0.0005) usleep((useconds_t)(ahead * 1e6));
            if (ahead < -0.5) {  // far behind (a loaded machine): do not catch up in a burst
                wall_start = wall_now();
                cycle_start = avr->cycle;
            }
            next_check = avr->cycle + F_CPU_HZ / 2000;  // every 0.5 ms of simulated time
        }
        int state = avr_run(avr);
        if (state == cpu_Done || state == cpu_Crashed) {
            fprintf(stderr, "trigger_board_harness: the AVR stopped (state %d)\n", state);
            fflush(stdout);
            _exit(1);
        }
    }
    fflush(stdout);
    _exit(0);  // not uart_pty_stop: it can hang in pthread_join
}
