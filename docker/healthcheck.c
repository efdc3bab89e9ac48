/* The image's HEALTHCHECK: GET http://127.0.0.1:PORT/PATH, exit 0 on a 200 answer, 1 otherwise.
 * A static C program instead of curl, so the runtime image needs no shell and no libcurl.
 *   vla-healthcheck [PORT [PATH]]     (defaults: 8000 /readyz; at most 3 s in all)
 * Built by docker/Dockerfile's build stage, or by docker/image.sh on the host:
 *   cc -O2 -static -s -o vla-healthcheck docker/healthcheck.c */
#include <arpa/inet.h>
#include <netinet/in.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/time.h>
#include <unistd.h>

int main(int argc, char **argv) {
    int port = argc > 1 ? atoi(argv[1]) : 8000;
    const char *path = argc > 2 ? argv[2] : "/readyz";
    if (port <= 0 || port > 65535 || path[0] != '/') {
        fprintf(stderr, "usage: vla-healthcheck [PORT [PATH]]\n");
        return 2;
    }
    alarm(3);
    int fd = socket(AF_INET, SOCK_STREAM, 0);
    if (fd < 0) return 1;
    struct timeval tv = {2, 0};
    setsockopt(fd, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof tv);
    setsockopt(fd, SOL_SOCKET, SO_SNDTIMEO, &tv, sizeof tv);
    struct sockaddr_in addr = {.sin_family = AF_INET, .sin_port = htons((unsigned short)port)};
    addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    if (connect(fd, (struct sockaddr *)&addr, sizeof addr) != 0) {
        perror("vla-healthcheck: connect");
        return 1;
    }
    char req[512];
    int n = snprintf(req, sizeof req, "GET %s HTTP/1.0\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n", path);
    if (n <= 0 || n >= (int)sizeof req || write(fd, req, (size_t)n) != n) return 1;
    char buf[64] = {0};
    size_t got = 0;
    while (got < 12) {
        ssize_t r = read(fd, buf + got, sizeof buf - 1 - got);
        if (r <= 0) break;
        got += (size_t)r;
    }
    close(fd);
    /* "HTTP/1.x 200" */
    if (got >= 12 && strncmp(buf, "HTTP/1.", 7) == 0 && strncmp(buf + 8, " 200", 4) == 0) return 0;
    fprintf(stderr, "vla-healthcheck: %s answered %.12s\n", path, got ? buf : "nothing");
    return 1;
}
