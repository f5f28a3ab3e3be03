fn main() {
    eprintln!("sdpgd: not wired yet");
    std::process::exit(2);
}
