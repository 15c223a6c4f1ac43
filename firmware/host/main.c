/* The host layer: the portable core on this machine, its serial port a pseudo-terminal.

   stdout: {"board": "/dev/pts/N"} first, then one JSON line per event (outputs changed,
   vented, and the answers to control lines). stdin: one control line at a time (see
   firmware/README.md), the test harness's knobs; end of file stops the program, so a
   parent that dies never leaves an orphan holding the pty.

   Two threads, as on the board: the main loop (serial bytes, control lines) and the
   watchdog timer, which vents on time even while the main loop is told to hang. */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <pthread.h>
#include <sched.h>
#include <signal.h>
#include <sys/prctl.h>
#include <stdbool.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "../core/board.h"

static pthread_mutex_t lock = PTHREAD_MUTEX_INITIALIZER;
static pthread_cond_t timer_wake;
static struct board board;
static int master_fd = -1, slave_fd = -1;
static bool responding = true;
static volatile sig_atomic_t stop_requested = 0;
static double last_fed_s = -1.0, watchdog_vented_s = -1.0;
static bool timer_realtime = false;
static int adc_fd = -1; /* --adc FILE: the monitors' analog inputs, 3 x u16 mV, little-endian */

static uint64_t now_us(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000u + (uint64_t)ts.tv_nsec / 1000u;
}

static double seconds(uint64_t us) { return (double)us / 1e6; }

static const char *state_name(uint8_t state)
{
    switch (state) {
    case STATE_VENTED: return "VENTED";
    case STATE_ACTIVE: return "ACTIVE";
    default: return "TRIPPED";
    }
}

/* -- the core's hardware ----------------------------------------------------------------- */

static bool hal_drive(void *ctx, const uint16_t mv[BOARD_CHANNELS])
{
    (void)ctx;
    (void)mv; /* a pty has no outputs: the "outputs" events are the outputs */
    return true;
}

static void hal_send(void *ctx, const uint8_t *bytes, size_t len)
{
    (void)ctx;
    if (master_fd < 0)
        return;
    /* A host that stops reading fills the pty: drop, as a USB CDC device does; never block. */
    ssize_t n = write(master_fd, bytes, len);
    (void)n;
}

static void hal_read_monitors(void *ctx, uint16_t mv[BOARD_CHANNELS])
{
    (void)ctx;
    uint8_t raw[2 * BOARD_CHANNELS];
    if (adc_fd < 0 || pread(adc_fd, raw, sizeof raw, 0) != (ssize_t)sizeof raw)
        return; /* nothing wired: 0 mV */
    for (int i = 0; i < BOARD_CHANNELS; i++)
        mv[i] = (uint16_t)(raw[2 * i] | raw[2 * i + 1] << 8);
}

static void hal_outputs(void *ctx, const uint16_t mv[BOARD_CHANNELS], uint64_t t)
{
    (void)ctx;
    printf("{\"event\": \"outputs\", \"volts\": [%.3f, %.3f, %.3f], \"t\": %.6f}\n",
           mv[0] / 1000.0, mv[1] / 1000.0, mv[2] / 1000.0, seconds(t));
    fflush(stdout);
}

static void hal_vented(void *ctx, enum board_vent_reason reason, uint64_t t)
{
    (void)ctx;
    static const char *names[] = {"power-on", "command", "watchdog", "internal"};
    if (reason == VENT_WATCHDOG)
        watchdog_vented_s = seconds(t);
    printf("{\"event\": \"vent\", \"reason\": \"%s\", \"t\": %.6f", names[reason], seconds(t));
    if (board.fed_since_boot)
        printf(", \"since_fed_s\": %.6f", seconds(t - board.last_fed_us));
    printf("}\n");
    fflush(stdout);
}

static void hal_fed(void *ctx, uint64_t t)
{
    (void)ctx;
    last_fed_s = seconds(t);
}

static const struct board_hal hal = {
    .ctx = NULL,
    .drive = hal_drive,
    .send = hal_send,
    .read_monitors = hal_read_monitors,
    .outputs_changed = hal_outputs,
    .vented = hal_vented,
    .fed = hal_fed,
};

/* -- the pty ----------------------------------------------------------------------------- */

static int open_pty(char *name, size_t size)
{
    int master = posix_openpt(O_RDWR | O_NOCTTY);
    if (master < 0 || grantpt(master) != 0 || unlockpt(master) != 0)
        return -1;
    if (ptsname_r(master, name, size) != 0)
        return -1;
    /* Keep our own slave open: a client closing its end then never makes reads fail. */
    int slave = open(name, O_RDWR | O_NOCTTY);
    if (slave < 0)
        return -1;
    struct termios tio;
    if (tcgetattr(slave, &tio) != 0)
        return -1;
    cfmakeraw(&tio); /* raw and no echo before anyone learns the path */
    if (tcsetattr(slave, TCSANOW, &tio) != 0)
        return -1;
    fcntl(master, F_SETFL, fcntl(master, F_GETFL) | O_NONBLOCK);
    master_fd = master;
    slave_fd = slave;
    return 0;
}

static void close_pty(void)
{
    if (master_fd >= 0)
        close(master_fd);
    if (slave_fd >= 0)
        close(slave_fd);
    master_fd = slave_fd = -1;
}

/* -- the watchdog timer thread ----------------------------------------------------------- */

static void *watchdog_thread(void *arg)
{
    (void)arg;
    /* The board's timer is an interrupt: ask for real-time priority and no timer slack
       (best effort: without the privilege it runs as an ordinary thread, a little later). */
    struct sched_param param = {.sched_priority = 10};
    timer_realtime = pthread_setschedparam(pthread_self(), SCHED_FIFO, &param) == 0;
    prctl(PR_SET_TIMERSLACK, 1UL, 0UL, 0UL, 0UL);
    pthread_mutex_lock(&lock);
    while (!stop_requested) {
        uint64_t deadline;
        if (board_deadline_us(&board, &deadline)) {
            if (board_watchdog(&board, now_us()))
                continue;
            struct timespec at = {.tv_sec = (time_t)(deadline / 1000000u),
                                  .tv_nsec = (long)(deadline % 1000000u) * 1000};
            pthread_cond_timedwait(&timer_wake, &lock, &at);
        } else {
            struct timespec at;
            clock_gettime(CLOCK_MONOTONIC, &at);
            at.tv_sec += 1;
            pthread_cond_timedwait(&timer_wake, &lock, &at);
        }
    }
    pthread_mutex_unlock(&lock);
    return NULL;
}

/* -- control lines ----------------------------------------------------------------------- */

static void print_status(const char *command)
{
    printf("{\"event\": \"done\", \"command\": \"%s\", \"state\": \"%s\", \"faults\": %u, "
           "\"millivolts\": [%u, %u, %u], \"watchdog_timeout_ms\": %u, \"bad_frames\": %u, "
           "\"frames\": %u, \"watchdog_trips\": %u, \"responding\": %s, \"pty\": %s, "
           "\"realtime_timer\": %s",
           command, state_name(board.state), board.faults, board.mv[0], board.mv[1], board.mv[2],
           board.watchdog_ms, board.bad_frames, (unsigned)board.frames,
           (unsigned)board.watchdog_trips, responding ? "true" : "false",
           master_fd >= 0 ? "true" : "false", timer_realtime ? "true" : "false");
    if (last_fed_s >= 0)
        printf(", \"fed_t\": %.6f", last_fed_s);
    if (watchdog_vented_s >= 0)
        printf(", \"watchdog_vented_t\": %.6f", watchdog_vented_s);
    printf("}\n");
    fflush(stdout);
}

static int hex_digit(char c)
{
    if (c >= '0' && c <= '9')
        return c - '0';
    if (c >= 'a' && c <= 'f')
        return c - 'a' + 10;
    if (c >= 'A' && c <= 'F')
        return c - 'A' + 10;
    return -1;
}

static void control(char *line)
{
    line[strcspn(line, "\r\n")] = '\0';
    char *arg = strchr(line, ' ');
    if (arg)
        *arg++ = '\0';
    uint64_t t = now_us();
    if (strcmp(line, "status") == 0) {
    } else if (strcmp(line, "respond") == 0 && arg) {
        responding = strcmp(arg, "on") == 0;
    } else if (strcmp(line, "trip-internal") == 0) {
        board_internal_fault(&board, t);
    } else if (strcmp(line, "reboot") == 0) {
        last_fed_s = watchdog_vented_s = -1.0;
        board_boot(&board, &hal, t, FAULT_POWER_ON);
    } else if (strcmp(line, "unplug") == 0) {
        close_pty();
    } else if (strcmp(line, "watchdog-ms") == 0 && arg) {
        board.watchdog_ms = (uint16_t)strtoul(arg, NULL, 10);
    } else if (strcmp(line, "inject") == 0 && arg) {
        uint8_t bytes[512];
        size_t n = 0;
        for (; arg[0] && arg[1] && n < sizeof bytes; arg += 2) {
            int hi = hex_digit(arg[0]), lo = hex_digit(arg[1]);
            if (hi < 0 || lo < 0)
                break;
            bytes[n++] = (uint8_t)(hi << 4 | lo);
        }
        hal_send(NULL, bytes, n);
    } else {
        printf("{\"event\": \"error\", \"message\": \"unknown control line: %s\"}\n", line);
        fflush(stdout);
        return;
    }
    print_status(line);
}

static void on_signal(int sig)
{
    (void)sig;
    stop_requested = 1;
}

int main(int argc, char **argv)
{
    char name[128];
    for (int i = 1; i < argc; i++) {
        if (strcmp(argv[i], "--adc") == 0 && i + 1 < argc) {
            adc_fd = open(argv[++i], O_RDONLY);
            if (adc_fd < 0) {
                perror(argv[i]);
                return 2;
            }
        } else {
            fprintf(stderr, "usage: labd-board [--adc FILE]\n");
            return 2;
        }
    }
    /* Every event line leaves at its newline even when stdout is a pipe (a harness must see
       a vent when it happens); the explicit flushes stay for the partial-line writers. */
    setvbuf(stdout, NULL, _IOLBF, 0);
    signal(SIGPIPE, SIG_IGN);
    struct sigaction sa = {.sa_handler = on_signal};
    sigaction(SIGTERM, &sa, NULL);
    sigaction(SIGINT, &sa, NULL);

    pthread_condattr_t attr;
    pthread_condattr_init(&attr);
    pthread_condattr_setclock(&attr, CLOCK_MONOTONIC);
    pthread_cond_init(&timer_wake, &attr);

    if (open_pty(name, sizeof name) != 0) {
        perror("labd-board: cannot open a pseudo-terminal");
        return 1;
    }
    printf("{\"board\": \"%s\"}\n", name);
    fflush(stdout);
    pthread_mutex_lock(&lock);
    board_boot(&board, &hal, now_us(), FAULT_POWER_ON); /* power on: vented, TRIPPED with POWER_ON */
    pthread_mutex_unlock(&lock);

    pthread_t timer;
    if (pthread_create(&timer, NULL, watchdog_thread, NULL) != 0) {
        perror("labd-board: cannot start the watchdog timer");
        return 1;
    }
    char line[2048];
    size_t line_len = 0;
    while (!stop_requested) {
        struct pollfd fds[2] = {{.fd = STDIN_FILENO, .events = POLLIN},
                                {.fd = master_fd, .events = POLLIN}};
        int n = poll(fds, master_fd >= 0 ? 2 : 1, 1000);
        if (n < 0) {
            if (errno == EINTR)
                continue;
            break;
        }
        /* serial bytes first: they arrived before any control line of the same wake-up */
        if (master_fd >= 0 && fds[1].revents & POLLIN) {
            uint8_t data[4096];
            ssize_t got = read(master_fd, data, sizeof data);
            if (got > 0 && responding) {
                pthread_mutex_lock(&lock);
                board_receive(&board, data, (size_t)got, now_us());
                pthread_cond_signal(&timer_wake); /* the deadline moved */
                pthread_mutex_unlock(&lock);
            }
        }
        if (fds[0].revents & (POLLIN | POLLHUP)) {
            ssize_t got = read(STDIN_FILENO, line + line_len, sizeof line - 1 - line_len);
            if (got <= 0)
                break; /* the parent closed our stdin or died */
            line_len += (size_t)got;
            char *newline;
            while ((newline = memchr(line, '\n', line_len)) != NULL) {
                *newline = '\0';
                pthread_mutex_lock(&lock);
                control(line);
                pthread_cond_signal(&timer_wake);
                pthread_mutex_unlock(&lock);
                size_t used = (size_t)(newline - line) + 1;
                memmove(line, newline + 1, line_len - used);
                line_len -= used;
            }
            if (line_len == sizeof line - 1)
                line_len = 0; /* an overlong line: drop it */
        }
    }
    pthread_mutex_lock(&lock);
    stop_requested = 1;
    pthread_cond_signal(&timer_wake);
    pthread_mutex_unlock(&lock);
    pthread_join(timer, NULL);
    close_pty();
    return 0;
}
