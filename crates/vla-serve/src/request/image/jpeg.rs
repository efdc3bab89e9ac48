//! A structural check of Huffman-coded JPEGs (baseline, extended and progressive), run before
//! the pixel decoder: zune-jpeg, like browsers, fills a short or garbled scan with grey and
//! returns success even in its strict mode. Here every scan's entropy-coded data must decode
//! (Huffman symbols only, no IDCT) to exactly the blocks the frame needs and end at a marker,
//! restart markers must come where the interval puts them, a progressive image must refine
//! every coefficient down to its last bit, and the file must end with EOI.

/// Why a JPEG was refused.
#[derive(Debug, thiserror::Error)]
#[error("corrupt JPEG: {0}")]
pub struct JpegError(String);

type Result<T> = std::result::Result<T, JpegError>;

fn err<T>(msg: impl Into<String>) -> Result<T> {
    Err(JpegError(msg.into()))
}

/// Checks the whole file; `Ok` means the decoder will see every block it needs.
pub fn check(data: &[u8]) -> Result<()> {
    if !data.starts_with(&[0xFF, 0xD8]) {
        return err("no start-of-image marker");
    }
    let mut file = File { data, pos: 2, frame: None, dc: Default::default(), ac: Default::default(), restart: 0 };
    file.walk()
}

/// One Huffman table, canonical: codes of each length are consecutive.
#[derive(Clone, Default)]
struct Huff {
    /// Per length 1..=16: (first code, index of its symbol, number of codes).
    lens: [(u32, usize, u32); 17],
    symbols: Vec<u8>,
    /// The codes of up to `FAST` bits by their next `FAST` bits: `length << 8 | symbol`, 0 = longer.
    fast: Vec<u16>,
}

const FAST: usize = 9;

impl Huff {
    fn parse(seg: &[u8]) -> Result<(Huff, usize)> {
        let counts = seg.get(..16).ok_or_else(|| JpegError("short DHT segment".into()))?;
        let total: usize = counts.iter().map(|&c| c as usize).sum();
        let symbols = seg.get(16..16 + total).ok_or_else(|| JpegError("DHT symbols past the segment".into()))?.to_vec();
        let (mut code, mut index, mut lens) = (0u32, 0usize, [(0, 0, 0); 17]);
        for (l, &n) in counts.iter().enumerate() {
            lens[l + 1] = (code, index, n as u32);
            code += n as u32;
            if code > 1 << (l + 1) {
                return err("Huffman table over-subscribed");
            }
            index += n as usize;
            code <<= 1;
        }
        let mut fast = vec![0u16; 1 << FAST];
        for (l, &(first, index, n)) in lens.iter().enumerate().take(FAST + 1).skip(1) {
            for c in 0..n as usize {
                let start = (first as usize + c) << (FAST - l);
                fast[start..start + (1 << (FAST - l))].fill(((l as u16) << 8) | symbols[index + c] as u16);
            }
        }
        Ok((Huff { lens, symbols, fast }, 16 + total))
    }

    fn decode(&self, bits: &mut Bits) -> Result<u8> {
        let peek = bits.peek(16);
        let hit = self.fast[(peek >> (16 - FAST)) as usize];
        if hit != 0 {
            bits.skip((hit >> 8) as u32)?;
            return Ok(hit as u8);
        }
        for l in FAST + 1..=16 {
            let (first, index, n) = self.lens[l];
            let code = peek >> (16 - l);
            if code >= first && code - first < n {
                bits.skip(l as u32)?;
                return Ok(self.symbols[index + (code - first) as usize]);
            }
        }
        err("invalid Huffman code")
    }
}

#[derive(Clone, Copy)]
struct Component {
    id: u8,
    h: usize,
    v: usize,
    /// Blocks across and down that hold image data.
    bw: usize,
    bh: usize,
}

struct Frame {
    progressive: bool,
    precision: u8,
    mcux: usize,
    mcuy: usize,
    comps: Vec<Component>,
    /// Per component: the successive-approximation bit each coefficient is known to (None = not yet sent).
    done: Vec<[Option<u8>; 64]>,
    /// Progressive: per component and block, which AC coefficients are nonzero so far.
    nonzero: Vec<Vec<u64>>,
}

struct File<'a> {
    data: &'a [u8],
    pos: usize,
    frame: Option<Frame>,
    dc: [Option<Huff>; 4],
    ac: [Option<Huff>; 4],
    restart: usize,
}

impl File<'_> {
    fn walk(&mut self) -> Result<()> {
        loop {
            if self.data.get(self.pos) != Some(&0xFF) {
                return err(match self.pos < self.data.len() {
                    true => format!("stray bytes where a marker belongs (offset {})", self.pos),
                    false => "no end-of-image marker".to_string(),
                });
            }
            while self.data.get(self.pos) == Some(&0xFF) {
                self.pos += 1;
            }
            let Some(&m) = self.data.get(self.pos) else { return err("no end-of-image marker") };
            self.pos += 1;
            match m {
                0xD9 => return self.complete(),
                0xD0..=0xD7 | 0x01 => continue,
                0xD8 | 0x00 => return err(format!("unexpected marker FF{m:02X}")),
                _ => self.segment(m)?,
            }
        }
    }

    fn segment(&mut self, m: u8) -> Result<()> {
        let len = match self.data.get(self.pos..self.pos + 2) {
            Some(b) => u16::from_be_bytes([b[0], b[1]]) as usize,
            None => return err("segment length past the end"),
        };
        let seg = match self.data.get(self.pos + 2..self.pos + len) {
            Some(s) if len >= 2 => s,
            _ => return err(format!("segment FF{m:02X} runs past the end")),
        };
        self.pos += len;
        match m {
            0xC0..=0xC2 => self.frame(seg, m == 0xC2),
            0xC3 | 0xC5..=0xC7 | 0xC9..=0xCF => err("lossless, hierarchical or arithmetic-coded JPEG is not supported"),
            0xC4 => self.tables(seg),
            0xDD => self.restart_interval(seg),
            0xDA => self.scan(seg),
            0xDC => err("DNL marker is not supported"),
            _ => Ok(()),
        }
    }

    fn frame(&mut self, s: &[u8], progressive: bool) -> Result<()> {
        if self.frame.is_some() {
            return err("second frame header");
        }
        let n = *s.get(5).ok_or_else(|| JpegError("short frame header".into()))? as usize;
        let (precision, h, w) = (s[0], u16::from_be_bytes([s[1], s[2]]) as usize, u16::from_be_bytes([s[3], s[4]]) as usize);
        if s.len() != 6 + 3 * n || n == 0 || n > 4 || h == 0 || w == 0 || !(precision == 8 || precision == 12) {
            return err("bad frame header");
        }
        let sampling = |c: &[u8]| ((c[1] >> 4) as usize, (c[1] & 15) as usize);
        let (hmax, vmax) = s[6..].chunks(3).map(sampling).fold((0, 0), |(a, b), (x, y)| (a.max(x), b.max(y)));
        let mut comps = Vec::new();
        for c in s[6..].chunks(3) {
            let (ch, cv) = sampling(c);
            if !(1..=4).contains(&ch) || !(1..=4).contains(&cv) {
                return err("bad sampling factors");
            }
            let blocks = |size: usize, f: usize, max: usize| (size * f).div_ceil(max).div_ceil(8);
            comps.push(Component { id: c[0], h: ch, v: cv, bw: blocks(w, ch, hmax), bh: blocks(h, cv, vmax) });
        }
        let nonzero = comps.iter().map(|c| if progressive { vec![0; c.bw * c.bh] } else { Vec::new() }).collect();
        let done = vec![[None; 64]; comps.len()];
        self.frame = Some(Frame { progressive, precision, mcux: w.div_ceil(8 * hmax), mcuy: h.div_ceil(8 * vmax), comps, done, nonzero });
        Ok(())
    }

    fn tables(&mut self, mut s: &[u8]) -> Result<()> {
        while let Some(&tc) = s.first() {
            let (class, id) = ((tc >> 4) as usize, (tc & 15) as usize);
            let (table, used) = Huff::parse(&s[1..])?;
            match (class, id) {
                (0, 0..=3) => self.dc[id] = Some(table),
                (1, 0..=3) => self.ac[id] = Some(table),
                _ => return err("bad Huffman table id"),
            }
            s = &s[1 + used..];
        }
        Ok(())
    }

    fn restart_interval(&mut self, s: &[u8]) -> Result<()> {
        let [a, b] = s else { return err("bad restart interval") };
        self.restart = u16::from_be_bytes([*a, *b]) as usize;
        Ok(())
    }

    fn scan(&mut self, s: &[u8]) -> Result<()> {
        let scan = self.scan_header(s)?;
        let mut frame = self.frame.take().ok_or_else(|| JpegError("scan before the frame header".into()))?;
        let mut bits = Bits { data: self.data, pos: self.pos, acc: 0, n: 0, at_marker: false };
        let result = Walker { frame: &mut frame, scan: &scan, eobrun: 0 }.run(&mut bits, self.restart);
        self.frame = Some(frame);
        self.pos = bits.pos;
        result
    }

    fn scan_header(&self, s: &[u8]) -> Result<Scan> {
        let frame = self.frame.as_ref().ok_or_else(|| JpegError("scan before the frame header".into()))?;
        let n = *s.first().ok_or_else(|| JpegError("empty scan header".into()))? as usize;
        if s.len() != 4 + 2 * n || n == 0 || n > 4 {
            return err("bad scan header");
        }
        let (ss, se, ah, al) = (s[1 + 2 * n] as usize, s[2 + 2 * n] as usize, s[3 + 2 * n] >> 4, s[3 + 2 * n] & 15);
        let kind = match (frame.progressive, ss, ah) {
            (false, _, _) if ss == 0 && se == 63 && ah == 0 && al == 0 => Kind::Sequential,
            (true, 0, 0) if se == 0 => Kind::DcFirst,
            (true, 0, _) if se == 0 => Kind::DcRefine,
            (true, 1.., 0) if se >= ss && se <= 63 && n == 1 => Kind::AcFirst,
            (true, 1.., _) if se >= ss && se <= 63 && n == 1 => Kind::AcRefine,
            _ => return err("bad spectral selection or successive approximation"),
        };
        let mut comps = Vec::new();
        for c in s[1..1 + 2 * n].chunks(2) {
            let index = frame.comps.iter().position(|f| f.id == c[0]).ok_or_else(|| JpegError("scan names an unknown component".into()))?;
            let dc = if matches!(kind, Kind::Sequential | Kind::DcFirst) { Some(self.table(&self.dc, c[1] >> 4)?) } else { None };
            let ac = if matches!(kind, Kind::DcFirst | Kind::DcRefine) { None } else { Some(self.table(&self.ac, c[1] & 15)?) };
            comps.push((index, dc, ac));
        }
        Ok(Scan { kind, ss, se, ah, al, comps })
    }

    fn table(&self, set: &[Option<Huff>; 4], id: u8) -> Result<Huff> {
        set.get(id as usize).cloned().flatten().ok_or_else(|| JpegError(format!("scan uses undefined Huffman table {id}")))
    }

    /// At EOI: every coefficient of every component must have been sent to its last bit.
    fn complete(&self) -> Result<()> {
        let frame = self.frame.as_ref().ok_or_else(|| JpegError("no frame header".into()))?;
        let want = if frame.progressive { 64 } else { 1 };
        match frame.done.iter().all(|d| d[..want].iter().all(|b| *b == Some(0))) {
            true => Ok(()),
            false => err("scans missing: not every component was fully coded before the end-of-image marker"),
        }
    }
}

#[derive(Clone, Copy, PartialEq, Debug)]
enum Kind {
    Sequential,
    DcFirst,
    DcRefine,
    AcFirst,
    AcRefine,
}

struct Scan {
    kind: Kind,
    ss: usize,
    se: usize,
    ah: u8,
    al: u8,
    /// Frame component index, DC and AC tables.
    comps: Vec<(usize, Option<Huff>, Option<Huff>)>,
}

/// Walks one scan's entropy-coded data.
struct Walker<'f, 's> {
    frame: &'f mut Frame,
    scan: &'s Scan,
    eobrun: u32,
}

impl Walker<'_, '_> {
    fn run(&mut self, bits: &mut Bits, restart: usize) -> Result<()> {
        self.record()?;
        let mcus = match self.scan.comps.len() {
            1 => self.frame.comps[self.scan.comps[0].0].bw * self.frame.comps[self.scan.comps[0].0].bh,
            _ => self.frame.mcux * self.frame.mcuy,
        };
        for mcu in 0..mcus {
            if restart > 0 && mcu > 0 && mcu % restart == 0 {
                bits.restart((mcu / restart - 1) % 8)?;
                self.eobrun = 0;
            }
            self.mcu(bits, mcu)?;
        }
        bits.finish()
    }

    /// Notes which coefficients this scan sends, refusing a scan that repeats or skips a bit.
    fn record(&mut self) -> Result<()> {
        let (ss, se, ah, al) = (self.scan.ss, self.scan.se, self.scan.ah, self.scan.al);
        let range = if self.scan.kind == Kind::Sequential { 0..=0 } else { ss..=se };
        for (c, _, _) in &self.scan.comps {
            for k in range.clone() {
                let ok = match self.frame.done[*c][k] {
                    None => ah == 0,
                    Some(prev) => ah != 0 && prev == ah && al + 1 == ah,
                };
                if !ok {
                    return err("a scan repeats or skips coefficient bits");
                }
                self.frame.done[*c][k] = Some(al);
            }
        }
        Ok(())
    }

    fn mcu(&mut self, bits: &mut Bits, mcu: usize) -> Result<()> {
        if self.scan.comps.len() == 1 {
            let (c, _, _) = &self.scan.comps[0];
            return self.block(bits, 0, *c, mcu);
        }
        for (i, (c, _, _)) in self.scan.comps.iter().enumerate() {
            for _ in 0..self.frame.comps[*c].h * self.frame.comps[*c].v {
                // Interleaved scans are DC or sequential: no per-block state.
                self.block(bits, i, *c, usize::MAX)?;
            }
        }
        Ok(())
    }

    fn block(&mut self, bits: &mut Bits, i: usize, comp: usize, index: usize) -> Result<()> {
        let (_, dc, ac) = &self.scan.comps[i];
        let max = self.frame.precision as u32 + 3;
        match self.scan.kind {
            Kind::Sequential => {
                magnitude(bits, dc, max)?;
                sequential_ac(bits, ac, max - 1)
            }
            Kind::DcFirst => magnitude(bits, dc, max).map(|_| ()),
            Kind::DcRefine => bits.skip(1),
            Kind::AcFirst => {
                let nz = self.frame.nonzero[comp].get_mut(index).ok_or_else(|| JpegError("block out of range".into()))?;
                ac_first(bits, ac, (self.scan.ss, self.scan.se), &mut self.eobrun, nz)
            }
            Kind::AcRefine => {
                let nz = self.frame.nonzero[comp].get_mut(index).ok_or_else(|| JpegError("block out of range".into()))?;
                ac_refine(bits, ac, (self.scan.ss, self.scan.se), &mut self.eobrun, nz)
            }
        }
    }
}

fn table(t: &Option<Huff>) -> Result<&Huff> {
    t.as_ref().ok_or_else(|| JpegError("missing Huffman table".into()))
}

/// A DC difference: its category, then that many bits.
fn magnitude(bits: &mut Bits, dc: &Option<Huff>, max: u32) -> Result<u32> {
    let s = table(dc)?.decode(bits)? as u32;
    if s > max {
        return err("DC category out of range");
    }
    bits.skip(s).map(|_| s)
}

fn sequential_ac(bits: &mut Bits, ac: &Option<Huff>, max: u32) -> Result<()> {
    let ac = table(ac)?;
    let mut k = 1;
    while k < 64 {
        let rs = ac.decode(bits)?;
        let (r, s) = ((rs >> 4) as usize, (rs & 15) as u32);
        if s == 0 {
            if r != 15 {
                break;
            }
            k += 16;
            continue;
        }
        k += r;
        if k > 63 || s > max {
            return err("AC coefficient out of range");
        }
        bits.skip(s)?;
        k += 1;
    }
    Ok(())
}

fn ac_first(bits: &mut Bits, ac: &Option<Huff>, (ss, se): (usize, usize), eobrun: &mut u32, nz: &mut u64) -> Result<()> {
    if *eobrun > 0 {
        *eobrun -= 1;
        return Ok(());
    }
    let ac = table(ac)?;
    let mut k = ss;
    while k <= se {
        let rs = ac.decode(bits)?;
        let (r, s) = ((rs >> 4) as usize, (rs & 15) as u32);
        if s == 0 {
            if r < 15 {
                *eobrun = (1 << r) - 1 + bits.read(r as u32)?;
                break;
            }
            k += 16;
            continue;
        }
        k += r;
        if k > se {
            return err("AC coefficient out of range");
        }
        bits.skip(s)?;
        *nz |= 1 << k;
        k += 1;
    }
    Ok(())
}

/// A refinement scan (libjpeg's `decode_mcu_AC_refine`): correction bits for coefficients
/// already nonzero, new coefficients of magnitude 1 placed among the zero ones.
fn ac_refine(bits: &mut Bits, ac: &Option<Huff>, (ss, se): (usize, usize), eobrun: &mut u32, nz: &mut u64) -> Result<()> {
    let ac = table(ac)?;
    let mut k = ss;
    if *eobrun == 0 {
        while k <= se {
            let rs = ac.decode(bits)?;
            let (mut r, s) = ((rs >> 4) as usize, rs & 15);
            if s > 1 {
                return err("refinement coefficient larger than 1");
            }
            if s == 1 {
                bits.skip(1)?;
            } else if r != 15 {
                *eobrun = (1 << r) + bits.read(r as u32)?;
                break;
            }
            while k <= se {
                if *nz & (1 << k) != 0 {
                    bits.skip(1)?;
                } else if r == 0 {
                    break;
                } else {
                    r -= 1;
                }
                k += 1;
            }
            if s == 1 {
                if k > se {
                    return err("AC coefficient out of range");
                }
                *nz |= 1 << k;
            }
            k += 1;
        }
    }
    if *eobrun > 0 {
        for k in k..=se {
            if *nz & (1 << k) != 0 {
                bits.skip(1)?;
            }
        }
        *eobrun -= 1;
    }
    Ok(())
}

/// Entropy-coded bits, MSB first, with `FF 00` unstuffed; stops at the first marker.
struct Bits<'a> {
    data: &'a [u8],
    pos: usize,
    acc: u64,
    n: u32,
    at_marker: bool,
}

impl Bits<'_> {
    fn fill(&mut self) {
        while self.n <= 56 && !self.at_marker {
            let Some(&b) = self.data.get(self.pos) else {
                self.at_marker = true;
                break;
            };
            if b == 0xFF {
                if self.data.get(self.pos + 1) != Some(&0) {
                    self.at_marker = true;
                    break;
                }
                self.pos += 1;
            }
            self.pos += 1;
            self.acc = (self.acc << 8) | b as u64;
            self.n += 8;
        }
    }

    /// The next `k` (<= 16) bits, zero-padded past the end of the scan.
    fn peek(&mut self, k: u32) -> u32 {
        self.fill();
        if k == 0 {
            return 0;
        }
        let mask = (1u64 << k) - 1;
        let v = if self.n >= k { self.acc >> (self.n - k) } else { self.acc << (k - self.n) };
        (v & mask) as u32
    }

    fn skip(&mut self, k: u32) -> Result<()> {
        self.fill();
        if k > self.n {
            return err("scan data ends before its last block");
        }
        self.n -= k;
        self.acc = if self.n == 0 { 0 } else { self.acc & (u64::MAX >> (64 - self.n)) };
        Ok(())
    }

    fn read(&mut self, k: u32) -> Result<u32> {
        let v = self.peek(k);
        self.skip(k).map(|_| v)
    }

    /// After a block run: only padding bits may remain before the marker.
    fn end_of_data(&mut self) -> Result<()> {
        self.fill();
        match self.at_marker && self.n < 8 {
            true => Ok(()),
            false => err("data after the scan's last block"),
        }
    }

    fn restart(&mut self, expect: usize) -> Result<()> {
        self.end_of_data()?;
        while self.data.get(self.pos) == Some(&0xFF) {
            self.pos += 1;
        }
        if self.data.get(self.pos) != Some(&(0xD0 + expect as u8)) {
            return err(format!("restart marker RST{expect} missing"));
        }
        self.pos += 1;
        (self.acc, self.n, self.at_marker) = (0, 0, false);
        Ok(())
    }

    fn finish(&mut self) -> Result<()> {
        self.end_of_data()
    }
}

#[cfg(test)]
mod tests {
    use base64::Engine as _;

    use super::check;

    /// A 24x16 progressive JPEG with a restart marker after every MCU and 2x2 chroma
    /// subsampling (libjpeg-turbo 2.1 `cjpeg -progressive -restart 1 -quality 90`).
    const PROGRESSIVE: &str = "/9j/4AAQSkZJRgABAQAAAQABAAD/2wBDAAMCAgMCAgMDAwMEAwMEBQgFBQQEBQoHBwYIDAoMDAsKCwsNDhIQDQ4RDgsLEBYQERMUFRUVDA8XGBYUGBIUFRT/2wBDAQMEBAUEBQkFBQkUDQsNFBQUFBQUFBQUFBQUFBQUFBQUFBQUFBQUFBQUFBQUFBQUFBQUFBQUFBQUFBQUFBQUFBT/wgARCAAQABgDASIAAhEBAxEB/8QAFgABAQEAAAAAAAAAAAAAAAAABgAH/8QAFgEBAQEAAAAAAAAAAAAAAAAABQIH/90ABAAC/9oADAMBAAIQAxAAAAHE1D5RY4G2WV1P/8QAGRAAAwEBAQAAAAAAAAAAAAAAAAQFAQID/90ABAAD/9oACAEBAAEFAl5QvJF5J//QXki8k8Zec5//xAAaEQACAgMAAAAAAAAAAAAAAAAABQEhAwQx/90ABAAC/9oACAEDAQE/AVb/AJZqvZnHR//EABsRAAIDAAMAAAAAAAAAAAAAAAECAAMEBRFh/9oACAECAQE/Ac90flMubpb7VU+kCf/EABgQAQEBAQEAAAAAAAAAAAAAAAAxAREh/90ABAAD/9oACAEBAAY/AoiP/9CI7ueP/8QAGBABAQADAAAAAAAAAAAAAAAAADEBIUH/2gAIAQEAAT8hmyZP/9CTJ1MYdf/dAAQAAv/aAAwDAQACAAMAAAAQOw//xAAVEQEBAAAAAAAAAAAAAAAAAAABAP/aAAgBAwEBPxCkspb/xAAYEQEAAwEAAAAAAAAAAAAAAAABABEhMf/aAAgBAgEBPxDnssRRYOJywUyf/8QAGBAAAwEBAAAAAAAAAAAAAAAAAAHxETH/3QAEAAP/2gAIAQEAAT8QmEAkH//QkEAyGV1suH//2Q==";

    fn baseline(w: u32, h: u32) -> Vec<u8> {
        let img = ::image::RgbImage::from_fn(w, h, |x, y| ::image::Rgb([(x * 3) as u8, (y * 5) as u8, (x ^ y) as u8]));
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, ::image::ImageFormat::Jpeg).map(|_| out.into_inner()).unwrap_or_default()
    }

    /// The three corruptions: cut at half with EOI appended, the middle 30 % removed,
    /// the last 40 % zeroed with the end marker kept.
    fn corruptions(j: &[u8]) -> [Vec<u8>; 3] {
        let n = j.len();
        let cut = [&j[..n / 2], &[0xFF, 0xD9]].concat();
        let middle = [&j[..n * 35 / 100], &j[n * 65 / 100..]].concat();
        let mut zeroed = j.to_vec();
        zeroed[n * 60 / 100..n - 2].fill(0);
        [cut, middle, zeroed]
    }

    #[test]
    fn whole_jpegs_pass_and_each_corruption_fails() {
        let progressive = base64::engine::general_purpose::STANDARD.decode(PROGRESSIVE).unwrap_or_default();
        for j in [baseline(224, 224), baseline(227, 131), baseline(1, 1), progressive] {
            assert!(check(&j).is_ok(), "{:?}", check(&j));
            if j.len() > 400 {
                for (i, bad) in corruptions(&j).iter().enumerate() {
                    assert!(check(bad).is_err(), "corruption {i} of a {}-byte JPEG passed", j.len());
                }
            }
        }
    }

    #[test]
    fn a_progressive_jpeg_without_its_last_scan_fails() {
        let j = base64::engine::general_purpose::STANDARD.decode(PROGRESSIVE).unwrap_or_default();
        let last_scan = j.windows(2).rposition(|w| w == [0xFF, 0xDA]).unwrap_or(0);
        assert!(last_scan > 0);
        let short = [&j[..last_scan], &[0xFF, 0xD9]].concat();
        assert!(check(&short).unwrap_err().to_string().contains("scans missing"));
        assert!(check(&j[..j.len() - 2]).unwrap_err().to_string().contains("end-of-image"));
    }
}
